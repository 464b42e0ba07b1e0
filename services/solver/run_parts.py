"""What the solver has received of one run, and what it lacks: its start, its segments by index, each slot's
sample blocks by block number, its end; and, once its end names how many of each there are, the segments and
blocks that did not come, to name them in a failure and to ask its station's retention for exactly those."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from services.solver.run_datasets import Block
from shared.wire.messages import RunCompleted, RunStarted, Segment
from shared.wire.results import RunSelection


@dataclass
class RunParts:
    station: str
    started: RunStarted | None = None
    segments: dict[int, Segment] = field(default_factory=dict)
    blocks: dict[int, dict[int, Block]] = field(default_factory=dict)
    completed: RunCompleted | None = None
    completed_at: float = 0.0
    #: Since when its station is off the bus (None while it is on it).
    lost_at: float | None = None
    #: Its station left the bus and came back while the run was assembled here.
    rejoined: bool = False
    last_seen: float = field(default_factory=time.monotonic)
    #: Bytes of the sample blocks held for it.
    size_bytes: int = 0
    #: Asking its station for what it lacks: since when (None: not asked), when last, whether an ask is out.
    repair_since: float | None = None
    repair_asked_at: float = 0.0
    repair_out: bool = False

    def serials(self) -> list[str]:
        return [s.unit_serial for s in self.started.slots] if self.started else []

    def missing(self) -> str:
        """What the run lacks, in words ("" once it has every part its end names)."""
        if self.started is None or self.completed is None:
            what = [w for w, got in (("start", self.started), ("end", self.completed)) if got is None]
            return f"the run's {' and '.join(what)} event{'s were' if len(what) > 1 else ' was'} not received"
        problems = []
        expected = self.started.segments_expected
        if self.completed.segments != expected:
            problems.append(f"the station measured {self.completed.segments} of {expected} segments")
        lost = sorted(set(range(self.completed.segments)) - set(self.segments))
        if lost:
            problems.append(f"segment event(s) {lost[:10]}{' ...' if len(lost) > 10 else ''} were not received")
        for slot, n in self.completed.blocks.items():
            gone = sorted(set(range(n)) - set(self.blocks.get(int(slot), {})))
            if gone:
                problems.append(f"slot {slot}: {len(gone)} of {n} sample blocks lost ({gone[:10]}"
                                f"{' ...' if len(gone) > 10 else ''})")
        return "; ".join(problems)

    def received(self) -> int:
        """How many of the run's messages came here (each once): to compare with what its station retains."""
        return (self.started is not None) + len(self.segments) + sum(map(len, self.blocks.values())) \
            + (self.completed is not None)

    def measured_short(self) -> bool:
        """The station itself measured fewer segments than its routine announced: they will never come."""
        return (self.started is not None and self.completed is not None
                and self.completed.segments != self.started.segments_expected)

    def held(self) -> RunSelection:
        """What is held here, for the station to send the rest."""
        return RunSelection.holding(self.segments, {slot: blocks.keys() for slot, blocks in self.blocks.items()})
