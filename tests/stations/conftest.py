from __future__ import annotations

import threading

import pytest


class ManualClock:
    """A clock the test moves by hand: simulated devices produce exactly what that time implies."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds

    def real_seconds(self, seconds: float) -> float:
        return 0.0

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        self.t += max(seconds, 0.0)
        return not (stop is not None and stop.is_set())


@pytest.fixture
def manual_clock() -> ManualClock:
    return ManualClock()
