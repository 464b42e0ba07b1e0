"""Time for the station: the real clock on a line, a scaled one when a simulator runs faster than life.

Everything that waits (dwell, settle, polling) waits on a clock, so a simulated routine at time scale
50 runs 50 times faster with the same timings in clock seconds. ``sleep`` returns early when ``stop``
is set, so a run can be aborted at once.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...
    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        """Wait; True if the whole time passed, False if ``stop`` was set."""
        ...

    def real_seconds(self, seconds: float) -> float:
        """How long ``seconds`` of this clock last in real time."""
        ...


class ScaledClock:
    """``now()`` advances ``scale`` clock seconds per real second (1.0: the real monotonic clock)."""

    def __init__(self, scale: float = 1.0) -> None:
        if scale <= 0:
            raise ValueError(f"time scale {scale} must be positive")
        self.scale = scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.scale

    def real_seconds(self, seconds: float) -> float:
        return seconds / self.scale

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        if seconds <= 0:
            return not (stop is not None and stop.is_set())
        if stop is None:
            time.sleep(seconds / self.scale)
            return True
        return not stop.wait(seconds / self.scale)
