"""The virtual clock: simulated time moves only in sleeps, by exactly the time asked, paced to the scale."""

from __future__ import annotations

import threading

import pytest

from stations.clock import VirtualClock


class FakeRealTime:
    """Real time the test owns: ``wait`` moves it forward instead of waiting."""

    def __init__(self) -> None:
        self.t = 100.0
        self.waited = 0.0

    def monotonic(self) -> float:
        return self.t

    def wait(self, seconds: float, stop: threading.Event | None) -> None:
        self.t += seconds
        self.waited += seconds


def clock(real: FakeRealTime, scale: float = 10.0, **kw: float) -> VirtualClock:
    return VirtualClock(scale, monotonic=real.monotonic, wait=real.wait, **kw)


def test_sleep_advances_simulated_time_by_exactly_the_time_asked() -> None:
    c = clock(FakeRealTime())
    expected = 0.0
    for s in (0.02, 0.3, 1.0, 0.02, 2.0):
        assert c.sleep(s)
        expected += s
        assert c.now() == expected  # exactly: the simulated devices' data depend on it
    assert c.sleep(0.0) and c.now() == expected


def test_sleeps_are_paced_to_the_time_scale_and_never_catch_up_faster() -> None:
    real = FakeRealTime()
    c = clock(real, scale=10.0)  # up to 50 ms of the caller's own work are credited
    c.sleep(1.0)
    assert real.waited == pytest.approx(0.1)  # 1 simulated second at 10x
    real.t += 0.03  # the caller works for 30 ms between sleeps: credited
    real.waited = 0.0
    c.sleep(1.0)
    assert real.waited == pytest.approx(0.07)
    real.t += 5.0  # starved for 5 s: the clock does not rush to make it up
    real.waited = 0.0
    c.sleep(2.0)
    assert real.waited == pytest.approx(0.2 - 0.05)
    assert c.now() == pytest.approx(4.0)


def test_time_moves_forward_inside_a_sleep_for_the_readers() -> None:
    real = FakeRealTime()
    seen: list[float] = []

    def wait(seconds: float, stop: threading.Event | None) -> None:
        seen.append(c.now())
        real.wait(seconds, stop)

    c = VirtualClock(1.0, slice_real_s=0.125, monotonic=real.monotonic, wait=wait)
    c.sleep(0.5)
    assert seen == [0.0, 0.125, 0.25, 0.375]  # what a reader sees at each slice
    assert c.now() == 0.5


def test_a_set_stop_event_ends_the_sleep_early() -> None:
    real = FakeRealTime()
    c = clock(real, scale=1.0)
    stop = threading.Event()
    stop.set()
    assert c.sleep(10.0, stop) is False
    assert c.now() < 10.0 and real.waited == 0.0


def test_add_lag_makes_only_the_next_sleep_longer() -> None:
    real = FakeRealTime()
    c = clock(real, scale=10.0)
    c.add_lag(5.0)
    c.sleep(0.02)
    assert c.now() == pytest.approx(5.02)
    assert real.waited == pytest.approx(0.502)
    c.sleep(0.02)
    assert c.now() == pytest.approx(5.04)


def test_a_real_clock_sleep_waits_real_time() -> None:
    c = VirtualClock(1e6)  # the real monotonic clock and waits
    assert c.sleep(1.0) and c.now() == 1.0
    assert c.real_seconds(2.0) == pytest.approx(2e-6)
    with pytest.raises(ValueError):
        VirtualClock(0.0)
