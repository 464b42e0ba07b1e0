"""Runs from the bus to the report's datasets: follows each run's events and sample blocks.

A run becomes datasets (``services.solver.run_datasets``) only when it is complete: its ``RunCompleted``
arrived, every segment the routine announced was received and every sample block of every slot is there
(block numbers 0..n-1, in any order, duplicates ignored). Lost blocks are waited for a grace period, then
the run is failed with the missing block numbers; an incomplete run is never fitted.

A station that leaves the bus (its token gone) keeps its runs for ``rejoin_grace_s``: a router restart or a
network hiccup is not a crash. Back within it, its runs go on; still gone after it, they are failed. A
station that came back says by its retained runs (``RetainedRuns``, asked for when it comes back) which runs
it still makes: a run it retains no longer (it restarted) or says it does not go on with is failed at once.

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
from shared.wire.results import RetainedRuns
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
    #: Since when its station is off the bus (None while it is on it).
    lost_at: float | None = None
    #: Its station left the bus and came back while the run was assembled here.
    rejoined: bool = False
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

    def station_lost(self, station: str) -> list[str]:
        """The station's token went away: its runs wait ``rejoin_grace_s`` for it to come back (``poll`` fails
        them after it). The ids of the runs it had here."""
        now = time.monotonic()
        runs = [(key, run) for key, run in self._runs.items() if run.station == station]
        for _, run in runs:
            if run.lost_at is None:
                run.lost_at = now
        return [key[1] for key, _ in runs]

    def station_back(self, station: str) -> list[str]:
        """The station's token came again: its runs go on. The ids of the runs it had here; its retained runs
        (``judge_listing``) then say which of them it still makes."""
        back = []
        for key, run in self._runs.items():
            if run.station == station:
                run.lost_at = None
                run.rejoined = True
                back.append(key[1])
        return back

    def judge_listing(self, listing: RetainedRuns) -> list[Outcome]:
        """A station's retained runs against its runs here: a run it does not go on with is failed now."""
        retained = {r.run_id: r for r in listing.runs}
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            if run.station != listing.station:
                continue
            kept = retained.get(key[1])
            if kept is None and run.rejoined:
                out.append(self._fail(key, f"station {run.station} came back on the bus without run {key[1]} in its "
                                           "retention: it restarted, and the run's messages went with it; nothing "
                                           "is fitted for it. Run the units again."))
            elif kept is not None and kept.running is False and not kept.complete:
                out.append(self._fail(key, f"station {run.station} does not go on with run {key[1]} (it restarted "
                                           f"during the run and keeps the {kept.messages} messages published before); "
                                           "the run is incomplete and nothing is fitted for it. Run the units again."))
        return out

    def poll(self) -> list[Outcome]:
        """Fail runs whose missing blocks did not come in time, whose station is gone past the rejoin grace,
        or that went silent."""
        now = time.monotonic()
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            rid = key[1]
            if run.completed is not None and now - run.completed_at > self.config.grace_s:
                out.append(self._fail(key, self._missing(run) or "the run's events are incomplete"))
            elif run.lost_at is not None and now - run.lost_at > (rejoin_s := self.config.rejoin_grace_s):
                out.append(self._fail(key, f"station {run.station} left the bus during run {rid} and has not come "
                                           f"back within rejoin_grace_s = {rejoin_s:g} s (crashed, or its network is "
                                           "down); nothing is fitted for it. Run the units again."))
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
