"""Time for the station: the real clock on a line, a virtual one when the hardware is simulated.

Everything that waits (dwell, settle, polling) waits on a clock. ``sleep`` returns early when ``stop``
is set, so a run can be aborted at once.

A simulated station runs on a :class:`VirtualClock`: simulated time advances only inside the agent's
``sleep``, by exactly the time asked for, so the simulated devices make the same samples for the same
seed however busy the machine is (a starved agent makes the demo slower, never its data different).
``ScaledClock(1.0)`` is the real monotonic clock, for real hardware and for simulated devices served to
another process.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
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


def _wait(seconds: float, stop: threading.Event | None) -> None:
    if stop is None:
        time.sleep(seconds)
    else:
        stop.wait(seconds)


class VirtualClock:
    """Simulated time that advances only while its (one) user sleeps.

    ``sleep(s)`` advances ``now()`` by exactly ``s``, paced to at most ``scale`` simulated seconds per real
    second. Inside a sleep ``now()`` moves forward in slices of ``slice_real_s`` real seconds, so readers
    see the samples as the devices make them, and ends at exactly the start plus ``s``. Time the caller
    spends working between sleeps is credited up to ``credit_real_s`` (the pacing does not add it on
    top); a caller further behind than that is not allowed to catch up faster than ``scale``.

    ``add_lag(s)`` makes the next sleep ``s`` longer, as a thread that was starved while the hardware went
    on (the ``lag`` fault of the simulator). ``monotonic`` and ``wait`` are the real time source and the
    real wait, replaceable in tests.
    """

    def __init__(self, scale: float = 1.0, *, slice_real_s: float = 0.005, credit_real_s: float = 0.05,
                 monotonic: Callable[[], float] = time.monotonic,
                 wait: Callable[[float, threading.Event | None], None] = _wait) -> None:
        if scale <= 0:
            raise ValueError(f"time scale {scale} must be positive")
        self.scale = scale
        self._slice_real_s = slice_real_s
        self._credit_real_s = credit_real_s
        self._monotonic = monotonic
        self._wait = wait
        self._t = 0.0
        self._due_real = monotonic()  # the real time at which the present simulated time was due
        self._lag_s = 0.0
        self._sleeping = threading.Lock()  # one sleeper at a time: simulated time has one owner

    def now(self) -> float:
        return self._t

    def real_seconds(self, seconds: float) -> float:
        return seconds / self.scale

    def add_lag(self, seconds: float) -> None:
        """The next ``sleep`` lasts ``seconds`` longer than asked (simulated time jumps inside it)."""
        self._lag_s += seconds

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        if seconds <= 0:
            return not (stop is not None and stop.is_set())
        with self._sleeping:
            total = seconds + self._lag_s
            self._lag_s = 0.0
            t0 = self._t
            target = t0 + total
            start_real = max(self._due_real, self._monotonic() - self._credit_real_s)
            due_real = start_real + total / self.scale
            while True:
                now_real = self._monotonic()
                if now_real >= due_real:
                    break
                if stop is not None and stop.is_set():  # aborted: keep the time that did pass
                    self._t = min(target, max(t0, t0 + (now_real - start_real) * self.scale))
                    self._due_real = now_real
                    return False
                self._t = min(target, max(t0, t0 + (now_real - start_real) * self.scale))
                self._wait(min(due_real - now_real, self._slice_real_s), stop)
            self._t = target  # exactly: the devices' data depend on it, not on how the slices fell
            self._due_real = due_real
        return not (stop is not None and stop.is_set())
