"""Runs from the bus to the report's datasets: follows each run's events and sample blocks.

A run becomes datasets (``services.solver.run_datasets``) only when it is complete: its ``RunCompleted``
arrived, every segment the routine announced was received and every sample block of every slot is there
(block numbers 0..n-1, in any order, duplicates ignored); an incomplete run is never fitted. What a run
still lacks ``grace_s`` after its end (lost on the way: a router restart, blocks dropped) is asked of its
station's retention, exactly those segments and blocks (``services.solver.run_parts``); a run fails, naming
them, only when the station answers without them or does not answer within ``repair_timeout_s``.

A station that leaves the bus (its token gone) keeps its runs for ``rejoin_grace_s``: a router restart or a
network hiccup is not a crash. Back within it, its runs go on; still gone after it, they are failed (the
grace counts only while the solver itself has its router). A
station that came back says by its retained runs (its listing, asked for when it comes back) which runs it
still makes: a run it retains no longer (it restarted) or says it does not go on with is failed at once.

Sample blocks of a run whose start has not come are held up to ``unstarted_max_bytes`` in all, whatever
their age: past it the oldest such run's blocks are dropped, logged (a flood of blocks of runs that never
start cannot grow the solver without bound).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from services.solver.config import SolverConfig
from services.solver.retrieval import StationListing
from services.solver.run_datasets import unit_dataset
from services.solver.run_parts import RunParts
from shared.unit_dataset import UnitDataset
from shared.wire.messages import RunAborted, RunCompleted, RunStarted, RunVerified, Segment
from shared.wire.results import RunSelection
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


@dataclass(frozen=True)
class Repair:
    """An ask for the parts a run lacks, to its station's retention: every part but those ``held``."""

    station: str
    run_id: str
    held: RunSelection


#: Run ids remembered after a run ended, so late messages of it are recognised (bounded: oldest forgotten).
_FINISHED_KEPT = 10_000


class RunAssembler:
    def __init__(self, config: SolverConfig | None = None) -> None:
        self.config = config or SolverConfig()
        # Runs are keyed by station and run id: one station's messages never touch another's run.
        self._runs: dict[tuple[str, str], RunParts] = {}
        self._finished: OrderedDict[tuple[str, str], None] = OrderedDict()
        #: Bytes of the blocks held for runs whose start has not come.
        self._unstarted_bytes = 0
        self._repairs: list[Repair] = []
        #: The solver has no router: nobody's absence counts (``bus``).
        self._offline = False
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

    def _run(self, station: str, run_id: str) -> RunParts | None:
        if (station, run_id) in self._finished:
            return None
        run = self._runs.setdefault((station, run_id), RunParts(station))
        run.last_seen = time.monotonic()
        return run

    def _pop(self, key: tuple[str, str]) -> RunParts:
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
            if run.completed is None:  # a replay brings it again: its grace runs from the first
                run.completed_at = time.monotonic()
            run.completed = event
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

    def bus(self, up: bool) -> None:
        """The solver lost its router (``up`` False) or has one again: the runs whose station is still gone
        then have the whole rejoin grace from now."""
        self._offline = not up
        if up:
            now = time.monotonic()
            for run in self._runs.values():
                if run.lost_at is not None:
                    run.lost_at = now

    def judge_listing(self, listing: StationListing) -> list[Outcome]:
        """A station's retained runs against its runs here: a run it does not go on with is failed now; one of
        which it retains more than came here (lost on the way: its end, segments, blocks) is asked for the rest."""
        retained = {r.run_id: r for r in listing.runs}
        now = time.monotonic()
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            if run.station != listing.station:
                continue
            kept = retained.get(key[1])
            # a station that keeps its runs on disk keeps a run whose routine ended through its restart: it
            # takes up the verification, and the run's data are all there to be fetched
            routine_done = kept is not None and (kept.complete or kept.state == "verifying")
            if kept is None and run.rejoined:
                out.append(self._fail(key, f"station {run.station} came back on the bus without run {key[1]} in its "
                                           "retention: it restarted, and the run's messages went with it; nothing "
                                           "is fitted for it. Run the units again."))
            elif kept is not None and listing.still_made(key[1]) is False and not routine_done:
                out.append(self._fail(key, f"station {run.station} does not go on with run {key[1]} (it restarted "
                                           f"during the run and keeps the {kept.messages} message(s) published "
                                           "before); the run is incomplete and nothing is fitted for it. Run the units "
                                           "again."))
            elif kept is not None and run.lost_at is None and (routine_done or kept.messages > run.received()):
                self._ask(key, run, now)  # the station retains more of it than came here: ask for the rest
        return out

    def poll(self) -> list[Outcome]:
        """Ask the stations for what their ended runs lack (``take_repairs``); fail the runs whose parts did
        not come in time, whose station is gone past the rejoin grace, or that went silent."""
        now = time.monotonic()
        cfg = self.config
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            rid = key[1]
            if run.lost_at is not None and not self._offline and now - run.lost_at > cfg.rejoin_grace_s:
                out.append(self._fail(key, f"station {run.station} left the bus during run {rid} and has not come "
                                           f"back within rejoin_grace_s = {cfg.rejoin_grace_s:g} s (crashed, or its "
                                           "network is down); nothing is fitted for it. Run the units again."))
            elif run.completed is not None and run.repair_since is not None \
                    and now - run.repair_since > cfg.repair_timeout_s:
                out.append(self._fail(key, f"{run.missing()}; station {run.station} did not send them within "
                                           f"repair_timeout_s = {cfg.repair_timeout_s:g} s of being asked; nothing is "
                                           "fitted for the run. Run the units again."))
            elif run.completed is not None and now - run.completed_at > cfg.grace_s:
                self._ask(key, run, now)  # what is still missing after the grace is not on its way: ask for it
            elif now - run.last_seen > cfg.idle_timeout_s:
                out.append(self._fail(key, f"nothing was received for run {rid} of station {run.station} for "
                                           f"{cfg.idle_timeout_s:g} s while the station stayed on the bus (hung or "
                                           "its messages are lost); nothing is fitted for it. Run the units again."))
        return out

    def _ask(self, key: tuple[str, str], run: RunParts, now: float) -> None:
        """Ask the run's station for what the run lacks, unless an ask is out, its station is off the bus, or
        it was asked less than ``grace_s`` ago."""
        if run.repair_out or run.lost_at is not None or now - run.repair_asked_at < self.config.grace_s:
            return
        if run.repair_since is None:
            run.repair_since = now
        run.repair_out = True
        run.repair_asked_at = now
        self._repairs.append(Repair(run.station, key[1], run.held()))

    def take_repairs(self) -> list[Repair]:
        """The asks for missing parts made since the last call, for the adopter to send."""
        out, self._repairs = self._repairs, []
        return out

    def repair_answered(self, station: str, run_id: str, answered: bool, reason: str = "") -> list[Outcome]:
        """The station's answer to an ask, after its messages were taken in. ``answered``: it sent what it
        retains of the run (or said it retains none: ``reason``); an ended run fails if it still lacks parts
        then. Not answered: it is asked again (an ended run until ``repair_timeout_s``)."""
        key = (station, run_id)
        run = self._runs.get(key)
        if run is None:  # completed by the answer, or ended otherwise
            return []
        run.repair_out = False
        if run.completed is None:  # still on its way (asked for what a blip lost): the rest comes as it is sent
            run.repair_since = None
            return []
        if not answered or not (missing := run.missing()):
            return []
        held = f" ({reason})" if reason else ""
        return [self._fail(key, f"{missing}; station {station}'s retention does not hold what is missing{held}; "
                                "nothing is fitted for the run. Run the units again.")]

    def _fail(self, key: tuple[str, str], reason: str, aborted: bool = False) -> RunFailed:
        run = self._pop(key)
        self._finish(key)
        run_id = key[1]
        self.counters["runs_failed"] += 1
        return RunFailed(run.station, run_id, run.serials(), reason, aborted)

    def _try_finish(self, key: tuple[str, str]) -> list[Outcome]:
        run = self._runs[key]
        if run.started is None or run.completed is None:
            return []
        missing = run.missing()
        if missing:
            # segments the station never measured will not come: fail now; lost blocks may still arrive
            return [self._fail(key, missing)] if run.measured_short() else []
        datasets = [unit_dataset(run.started, run.segments, run.blocks.get(slot.slot, {}), slot.slot)
                    for slot in run.started.slots]
        self._pop(key)
        self._finish(key)
        self.counters["runs_ready"] += 1
        return [RunReady(run.started, run.completed, datasets, time.monotonic())]
