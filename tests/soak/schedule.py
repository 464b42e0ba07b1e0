"""The soak's faults, drawn from a seed: what happens to the line and when, relative to the soak's start.

Instant faults (``kill -9`` of a service or a station, a router restart) are one step each; a fault that
lasts (sample blocks dropped by the router, a full results disk) is a ``begin`` and an ``end`` step. The same
seed, window and stations give the same schedule, so a failing soak can be run again exactly."""

from __future__ import annotations

import random
from dataclasses import dataclass

#: Instant faults, and how many of each a soak draws.
INSTANT = {"router restart": 2, "solver kill -9": 2, "results kill -9": 2, "station kill -9": 5}
#: Lasting faults, how many of each (never two of one kind at once) and how long each lasts, seconds.
LASTING = {"blocks dropped": (2, 20.0, 40.0), "results disk full": (2, 20.0, 40.0)}
#: Stations whose sample blocks one "blocks dropped" fault thins out at the router.
DROPPED_STATIONS = 2


@dataclass(frozen=True)
class Step:
    """One thing done to the line ``at_s`` seconds after the soak started: ``fault`` on ``targets`` (the
    stations it hits, if any); ``phase`` is ``"at"`` for an instant fault, ``"begin"`` or ``"end"`` for one
    that lasts."""

    at_s: float
    fault: str
    phase: str = "at"
    targets: tuple[str, ...] = ()

    def describe(self) -> str:
        on = f" ({', '.join(self.targets)})" if self.targets else ""
        what = self.fault if self.phase == "at" else f"{self.fault} {self.phase}s"
        return f"{what}{on}"


def draw(seed: int, window_s: float, stations: list[str]) -> list[Step]:
    """The faults of a soak of ``window_s`` seconds over ``stations``, in time order: all in the window's
    middle (its first tenth shows the line before any fault, its last tenth that it recovered)."""
    rng = random.Random(seed)
    earliest_s, latest_s = 0.1 * window_s, 0.9 * window_s
    steps: list[Step] = []
    for fault, count in INSTANT.items():
        for _ in range(count):
            targets: tuple[str, ...] = (rng.choice(stations),) if fault.startswith("station") else ()
            steps.append(Step(rng.uniform(earliest_s, latest_s), fault, targets=targets))
    for fault, (count, shortest_s, longest_s) in LASTING.items():
        # one of a kind at a time: each in its own slice of the window, at a random place in it
        slice_s = (latest_s - earliest_s) / count
        for i in range(count):
            length_s = rng.uniform(shortest_s, min(longest_s, slice_s))
            begin_s = earliest_s + i * slice_s + rng.uniform(0.0, slice_s - length_s)
            targets = tuple(sorted(rng.sample(stations, DROPPED_STATIONS))) if fault == "blocks dropped" else ()
            steps += [Step(begin_s, fault, "begin", targets), Step(begin_s + length_s, fault, "end", targets)]
    return sorted(steps, key=lambda s: s.at_s)
