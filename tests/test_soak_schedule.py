"""The chaos soak's schedule (``tests.soak.schedule``): one seed, one schedule; every fault in the window's
middle; a lasting fault ends after it begins, never two of one kind at once."""

from __future__ import annotations

from tests.soak.schedule import INSTANT, LASTING, draw

STATIONS = [f"sim-{i:02d}" for i in range(1, 17)]


def test_a_seed_gives_one_schedule_and_another_seed_another() -> None:
    assert draw(7, 240.0, STATIONS) == draw(7, 240.0, STATIONS)
    assert draw(7, 240.0, STATIONS) != draw(8, 240.0, STATIONS)


def test_every_fault_lands_in_the_windows_middle_in_time_order() -> None:
    for seed in range(50):
        steps = draw(seed, 240.0, STATIONS)
        assert [s.at_s for s in steps] == sorted(s.at_s for s in steps)
        assert all(24.0 <= s.at_s <= 216.0 for s in steps)
        assert len([s for s in steps if s.phase == "at"]) == sum(INSTANT.values())
        for fault, (count, shortest_s, longest_s) in LASTING.items():
            begins = [s for s in steps if s.fault == fault and s.phase == "begin"]
            ends = [s for s in steps if s.fault == fault and s.phase == "end"]
            assert len(begins) == len(ends) == count
            for b, e in zip(begins, ends, strict=True):
                assert b.targets == e.targets and shortest_s <= e.at_s - b.at_s <= longest_s
            # one at a time: each ends before the next of its kind begins
            assert all(e.at_s <= b.at_s for e, b in zip(ends, begins[1:], strict=False))
        assert all(s.targets and set(s.targets) <= set(STATIONS) for s in steps
                   if s.fault in ("station kill -9", "blocks dropped"))
