"""The run in progress as the agent's parts share it: its id, step and progress, the slots taking part, the
segment marks on their samples, and the two ways it ends early (an abort of the run, a stop of the station),
which every wait of every part checks."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from shared.errors import DeviceError
from stations.clock import Clock
from stations.reader import SegmentStats, SlotReader


@dataclass(frozen=True)
class Mark:
    """A segment boundary: the station clock, each slot's next sequence number and the statistics of the
    samples since the mark before."""

    t_s: float
    seq: dict[int, int]
    stats: dict[int, SegmentStats]


@dataclass
class RunContext:
    clock: Clock
    #: Set to abort the run in progress (``abort_reason`` says why); cleared as a run begins.
    aborted: threading.Event = field(default_factory=threading.Event)
    abort_reason: str = ""
    #: Set when the station stops for good: ends every wait of the agent and its supervision.
    closing: threading.Event = field(default_factory=threading.Event)
    stop_reason: str = ""
    run_id: str | None = None
    step: int = 0
    segments_done: int = 0
    #: Verification poses measured in the run.
    verified_done: int = 0
    #: The readers of the slots the run has a unit in.
    active: dict[int, SlotReader] = field(default_factory=dict)
    #: Per slot the raw gyro's mean over the run's last still segment (settle detection's reference).
    still_gyro: dict[int, np.ndarray] = field(default_factory=dict)

    def abort(self, reason: str, keep_first: bool = False) -> None:
        """Abort the run with ``reason`` (``keep_first``: unless it is aborted already for another)."""
        self.abort_reason = (self.abort_reason or reason) if keep_first else reason
        self.aborted.set()

    def check(self) -> None:
        """Raise ``DeviceError`` when the station stops or the run is aborted."""
        if self.closing.is_set():
            raise DeviceError(self.stop_reason or "the station is stopping")
        if self.aborted.is_set():
            raise DeviceError(self.abort_reason or "run aborted")

    def wait(self, seconds: float) -> None:
        """Sleep ``seconds`` on the station clock; an abort or a stop ends it, raising."""
        if not self.clock.sleep(seconds, self.aborted):
            self.check()

    def mark(self) -> Mark:
        marks = {slot: r.mark() for slot, r in self.active.items()}
        # the clock is read as the marks are taken: what the devices had sent by now
        return Mark(self.clock.now(), {s: m[0] for s, m in marks.items()}, {s: m[1] for s, m in marks.items()})
