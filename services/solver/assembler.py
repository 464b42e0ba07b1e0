"""Runs from the bus to the report's datasets: follows each run's events and sample blocks.

A run becomes datasets (``services.solver.run_datasets``) only when it is complete: its ``RunCompleted``
arrived, every segment the routine announced was received and every sample block of every slot is there
(block numbers 0..n-1, in any order, duplicates ignored). Lost blocks are waited for a grace period, then
the run is failed with the missing block numbers; an incomplete run is never fitted.

Sample blocks of a run whose start has not come are held up to ``unstarted_max_bytes`` in all, whatever
their age: past it the oldest such run's blocks are dropped, logged (a flood of blocks of runs that never
start cannot grow the solver without bound).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from services.solver.config import SolverConfig
from services.solver.run_datasets import Block, unit_dataset
from shared.unit_dataset import UnitDataset
from shared.wire.messages import RunAborted, RunCompleted, RunStarted, RunVerified, Segment
from shared.wire.samples import SampleBlockHeader

log = logging.getLogger("linecal.solver")

@dataclass(frozen=True)
class RunReady:
    started: RunStarted
    completed: RunCompleted
    datasets: list[UnitDataset]
    #: Monotonic time of the run's last event, for latency figures.
    ready_at: float


@dataclass(frozen=True)
class RunFailed:
    station: str
    run_id: str
    serials: list[str]
    reason: str
    #: The station itself aborted the run (``run_aborted``), as against data lost or a station gone.
    aborted: bool = False


Outcome = RunReady | RunFailed


@dataclass
class _Run:
    station: str
    started: RunStarted | None = None
    segments: dict[int, Segment] = field(default_factory=dict)
    blocks: dict[int, dict[int, Block]] = field(default_factory=dict)
    completed: RunCompleted | None = None
    completed_at: float = 0.0
    lost_at: float | None = None
    last_seen: float = field(default_factory=time.monotonic)
    #: Bytes of the sample blocks held for it.
    size_bytes: int = 0


#: Run ids remembered after a run ended, so late messages of it are recognised (bounded: oldest forgotten).
_FINISHED_KEPT = 10_000


class RunAssembler:
    def __init__(self, config: SolverConfig | None = None) -> None:
        self.config = config or SolverConfig()
        # Runs are keyed by station and run id: one station's messages never touch another's run.
        self._runs: dict[tuple[str, str], _Run] = {}
        self._finished: OrderedDict[tuple[str, str], None] = OrderedDict()
        #: Bytes of the blocks held for runs whose start has not come.
        self._unstarted_bytes = 0
        self.counters = {"blocks": 0, "duplicate_blocks": 0, "late_blocks": 0, "runs_ready": 0, "runs_failed": 0,
                         "unstarted_blocks_dropped": 0}

    def in_progress(self) -> list[str]:
        return sorted(rid for _, rid in self._runs)

    def has(self, station: str, run_id: str) -> bool:
        """The run is being assembled here."""
        return (station, run_id) in self._runs

    def finished(self, station: str, run_id: str) -> bool:
        """The run ended here (ready or failed) and is remembered."""
        return (station, run_id) in self._finished

    def knows(self, station: str, run_id: str) -> bool:
        return self.has(station, run_id) or self.finished(station, run_id)

    def _run(self, station: str, run_id: str) -> _Run | None:
        if (station, run_id) in self._finished:
            return None
        run = self._runs.setdefault((station, run_id), _Run(station))
        run.last_seen = time.monotonic()
        return run

    def _pop(self, key: tuple[str, str]) -> _Run:
        run = self._runs.pop(key)
        if run.started is None:
            self._unstarted_bytes -= run.size_bytes
        return run

    def _finish(self, key: tuple[str, str]) -> None:
        self._finished[key] = None
        while len(self._finished) > _FINISHED_KEPT:
            self._finished.popitem(last=False)

    def on_block(self, station: str, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> list[Outcome]:
        run = self._run(station, header.run_id)
        if run is None:
            self.counters["late_blocks"] += 1
            return []
        self.counters["blocks"] += 1
        per_slot = run.blocks.setdefault(header.slot, {})
        if header.block in per_slot:
            self.counters["duplicate_blocks"] += 1
            return []
        per_slot[header.block] = (seq, data)
        size = seq.nbytes + data.nbytes
        run.size_bytes += size
        if run.started is None:
            self._unstarted_bytes += size
            if self._unstarted_bytes > self.config.unstarted_max_bytes:
                self._drop_unstarted()
                if (station, header.run_id) not in self._runs:
                    return []
        return self._try_finish((station, header.run_id))

    def _drop_unstarted(self) -> None:
        """Drop the blocks of the runs without a start, oldest first, until they fit ``unstarted_max_bytes``."""
        limit = self.config.unstarted_max_bytes
        for key in [k for k, r in self._runs.items() if r.started is None]:
            if self._unstarted_bytes <= limit:
                return
            run = self._pop(key)  # not finished: if its start comes after all, what it lacks is fetched again
            n = sum(len(b) for b in run.blocks.values())
            self.counters["unstarted_blocks_dropped"] += n
            log.warning("dropped %d sample block(s) (%.1f MiB) of run %s of station %s: its start never came, and "
                        "the blocks of runs without a start exceed unstarted_max_bytes = %d bytes; if the run is "
                        "real, its start and blocks can still be fetched from the station's retention", n,
                        run.size_bytes / 2**20, key[1], key[0], limit)

    def on_event(self, station: str, event: RunStarted | Segment | RunCompleted | RunAborted | RunVerified
                 ) -> list[Outcome]:
        if isinstance(event, RunVerified):  # after the fit, not part of the run's data: the solver takes it
            return []
        run = self._run(station, event.run_id)
        if run is None:
            return []
        if isinstance(event, RunStarted):
            if event.station != station:
                return [self._fail((station, event.run_id), f"run {event.run_id} was announced for station "
                                                             f"{event.station!r} under station {station!r}'s key")]
            if run.started is None:  # its blocks are no longer those of a run without a start
                self._unstarted_bytes -= run.size_bytes
            run.started = event
        elif isinstance(event, Segment):
            run.segments[event.index] = event
        elif isinstance(event, RunCompleted):
            run.completed = event
            run.completed_at = time.monotonic()
        else:
            return [self._fail((station, event.run_id), f"the station aborted the run: {event.reason}", aborted=True)]
        return self._try_finish((station, event.run_id))

    def station_lost(self, station: str) -> bool:
        """The station's liveliness token went away. Its unfinished runs are failed by ``poll`` unless their
        last messages, which may still be on their way, arrive within the grace period. True if it had any."""
        now = time.monotonic()
        lost = False
        for run in self._runs.values():
            if run.station == station and run.completed is None:
                run.lost_at = now
                lost = True
        return lost

    def poll(self) -> list[Outcome]:
        """Fail runs whose missing blocks, or whose end after their station left, did not come in time."""
        now = time.monotonic()
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            rid = key[1]
            if run.completed is not None and now - run.completed_at > self.config.grace_s:
                out.append(self._fail(key, self._missing(run) or "the run's events are incomplete"))
            elif run.completed is None and run.lost_at is not None and now - run.lost_at > self.config.grace_s:
                out.append(self._fail(key, f"station {run.station} left the bus before the run completed "
                                           "(crashed or disconnected); nothing is fitted for it. Run the units again."))
            elif now - run.last_seen > (idle_s := self.config.idle_timeout_s):
                out.append(self._fail(key, f"nothing was received for run {rid} of station {run.station} for "
                                           f"{idle_s:g} s while the station stayed on the bus (hung or its messages "
                                           "are lost); nothing is fitted for it. Run the units again."))
        return out

    def _fail(self, key: tuple[str, str], reason: str, aborted: bool = False) -> RunFailed:
        run = self._pop(key)
        self._finish(key)
        run_id = key[1]
        self.counters["runs_failed"] += 1
        serials = [s.unit_serial for s in run.started.slots] if run.started else []
        return RunFailed(run.station, run_id, serials, reason, aborted)

    def _missing(self, run: _Run) -> str:
        if run.started is None or run.completed is None:
            return "the run's start or end event was not received"
        problems = []
        expected = run.started.segments_expected
        if run.completed.segments != expected:
            problems.append(f"the station measured {run.completed.segments} of {expected} segments")
        got = sorted(run.segments)
        if got != list(range(run.completed.segments)):
            lost = sorted(set(range(run.completed.segments)) - set(got))
            problems.append(f"segment event(s) {lost[:10]} were not received")
        for slot, n in run.completed.blocks.items():
            have = run.blocks.get(int(slot), {})
            lost = sorted(set(range(n)) - set(have))
            if lost:
                problems.append(f"slot {slot}: {len(lost)} of {n} sample blocks lost ({lost[:10]})")
        return "; ".join(problems)

    def _try_finish(self, key: tuple[str, str]) -> list[Outcome]:
        run = self._runs[key]
        if run.started is None or run.completed is None:
            return []
        missing = self._missing(run)
        if missing:
            # segments the station never measured will not come: fail now; lost blocks may still arrive
            if run.completed.segments != run.started.segments_expected:
                return [self._fail(key, missing)]
            return []
        datasets = [unit_dataset(run.started, run.segments, run.blocks.get(slot.slot, {}), slot.slot)
                    for slot in run.started.slots]
        self._pop(key)
        self._finish(key)
        self.counters["runs_ready"] += 1
        return [RunReady(run.started, run.completed, datasets, time.monotonic())]
