"""The solver's ears: every station's events and sample blocks, validated, into the run assembler.

Zenoh delivers on its own threads; messages go through a queue to one worker so the assembler needs no
locks. A message that fails validation is logged with its key and reason, counted, and dropped: it never
stops the service. A run's messages fetched again from its station (``replay``) take the same path.
Messages of a run this solver does not own (``accept``) are not assembled, unless it assembles the run
already (ownership moved while it ran: the new owner fetches the run, see ``services.solver.ownership``).
A ``RunVerified`` (the verification phase, after the fit) is no part of the run's data: it goes to
``on_verified`` (with whether it was fetched again), never to the assembler; so does a ``RunAborted`` of a
run assembled already (``on_aborted``: it will not be verified).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable

import zenoh
from pydantic import ValidationError

from services.solver.assembler import Outcome, Repair, RunAssembler
from services.solver.config import SolverConfig
from services.solver.presence import StationPresence
from services.solver.retrieval import Fetched, StationListing
from shared.errors import DataError
from shared.logtext import LOGGED_REASON, printable
from shared.wire.keys import LineKeys, station_of
from shared.wire.messages import EVENT, RunAborted, RunStarted, RunVerified
from shared.wire.samples import decode_block

log = logging.getLogger("linecal.solver")

_STOP = object()
#: Messages waiting for the worker; past this the newest are dropped and counted (their runs then fail for
#: lost blocks), so a flood cannot grow the solver without bound.
QUEUE_MAX = 20_000


class StationIntake:
    def __init__(self, session: zenoh.Session, config: SolverConfig, on_outcome: Callable[[Outcome], None],
                 accept: Callable[[str, str], bool] | None = None,
                 on_fatal: Callable[[str], None] | None = None,
                 on_station: Callable[[str, bool], None] | None = None,
                 on_partial: Callable[[str, str], None] | None = None,
                 on_verified: Callable[[str, RunVerified, bool], None] | None = None,
                 on_aborted: Callable[[str, RunAborted], None] | None = None,
                 presence: StationPresence | None = None,
                 on_repair: Callable[[Repair], None] | None = None,
                 on_started: Callable[[RunStarted], None] | None = None) -> None:
        self.keys = LineKeys(config.line)
        self.config = config
        self.assembler = RunAssembler(config)
        self.rejected: Counter[str] = Counter()
        self.presence = presence or StationPresence()
        #: Messages of runs another solver owns (not assembled here), and messages fetched again.
        self.counters = {"not_owned": 0, "replayed": 0}
        self._on_outcome = on_outcome
        self._accept = accept
        self._on_fatal = on_fatal
        self._on_station = on_station
        self._on_partial = on_partial
        self._on_verified = on_verified
        self._on_started = on_started
        self._on_aborted = on_aborted
        self._on_repair = on_repair
        #: Runs taken up here after their start (their owner went): the rest is fetched from the station.
        self.partial: OrderedDict[tuple[str, str], None] = OrderedDict()
        self._queue: queue.Queue[object] = queue.Queue(maxsize=QUEUE_MAX)
        self._handled = threading.Condition()
        self._worker = threading.Thread(target=self._work, name="solver intake", daemon=True)
        self._worker.start()
        self._subs = [
            session.declare_subscriber(self.keys.all_stations("samples"), lambda s: self._offer("samples", s)),
            session.declare_subscriber(self.keys.all_stations("events"), lambda s: self._offer("events", s)),
            session.liveliness().declare_subscriber(self.keys.all_stations("alive"),
                                                    lambda s: self._offer("alive", s), history=True),
        ]

    def _offer(self, kind: str, sample: zenoh.Sample) -> None:
        """From Zenoh's thread: never block it; a full queue drops the message and counts it."""
        try:
            self._queue.put_nowait((kind, sample))
        except queue.Full:
            self.rejected["overflow"] += 1

    def replay(self, station: str, messages: list[tuple[str, bytes]], timeout_s: float = 30.0) -> bool:
        """Feed a run's messages fetched from its station (``events`` or ``samples``, in order); False if the
        intake stayed full for ``timeout_s`` (the caller fetches again later)."""
        try:
            self._queue.put(("replay", station, messages), timeout=timeout_s)
        except queue.Full:
            return False
        return True

    def repaired(self, repair: Repair, got: Fetched, timeout_s: float = 30.0) -> bool:
        """The station's answer to an ask for what a run lacks (``Repair``): its messages are taken in, then
        the run is judged; False if the intake stayed full for ``timeout_s`` (the run is asked for again)."""
        try:
            self._queue.put(("repaired", repair, got), timeout=timeout_s)
        except queue.Full:
            return False
        return True

    def bus(self, up: bool) -> None:
        """From Zenoh's thread: the solver lost its router (``up`` False) or has one again."""
        self.presence.bus(up)
        try:
            self._queue.put_nowait(("bus", up))
        except queue.Full:
            self.rejected["overflow"] += 1

    def listed(self, listing: StationListing) -> None:
        """A station's retained runs (from the adopter's sweep), for the assembler to judge its runs by."""
        try:
            self._queue.put_nowait(("listing", listing))
        except queue.Full:  # the next sweep brings it again
            self.rejected["overflow"] += 1

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` holds (checked after every message the intake handles)."""
        with self._handled:
            return self._handled.wait_for(predicate, timeout_s)

    def _reject(self, kind: str, key: str, reason: str) -> None:
        self.rejected[kind] += 1
        log.warning("rejected a message on %s: %s", printable(key), printable(reason, LOGGED_REASON))

    def _work(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # the solver cannot work without its intake: say so, and stop
            log.critical("the solver's intake thread died: %r", exc, exc_info=True)
            if self._on_fatal is not None:
                self._on_fatal(f"the intake thread died: {exc!r}")

    def _loop(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.25)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            outcomes: list[Outcome] = []
            if isinstance(item, tuple) and item[0] == "replay":
                outcomes = self._replayed(item[1], item[2])
            elif isinstance(item, tuple) and item[0] == "bus":
                self.assembler.bus(item[1])
                log.info("the solver has its router again: a station still gone has rejoin_grace_s from now"
                         if item[1] else "the solver lost its router: until it is back, no station counts as gone")
            elif isinstance(item, tuple) and item[0] == "listing":
                outcomes = self.assembler.judge_listing(item[1])
            elif isinstance(item, tuple) and item[0] == "repaired":
                outcomes = self._repaired(item[1], item[2])
            elif isinstance(item, tuple):
                try:
                    outcomes = self._handle(*item)
                except Exception:  # a message the assembler cannot digest must not stop the intake
                    log.exception("handling a message on %s failed; it is dropped", item[1].key_expr)
                    self.rejected["internal"] += 1
            outcomes += self.assembler.poll()
            for repair in self.assembler.take_repairs():
                if self._on_repair is not None:
                    self._on_repair(repair)
                else:  # nobody to ask: the run waits for its repair timeout
                    self.assembler.repair_answered(repair.station, repair.run_id, False)
            with self._handled:
                self._handled.notify_all()
            for outcome in outcomes:
                try:
                    self._on_outcome(outcome)
                except Exception:  # a bug downstream must not stop the intake
                    log.exception("handling the outcome of run %s failed", getattr(outcome, "run_id", "?"))

    def _replayed(self, station: str, messages: list[tuple[str, bytes]]) -> list[Outcome]:
        outcomes: list[Outcome] = []
        key = self.keys.station(station, "runs")
        for kind, payload in messages[:1]:
            with contextlib.suppress(DataError, ValidationError, ValueError):
                rid = (decode_block(payload)[0].run_id if kind == "samples"
                       else EVENT.validate_json(payload).run_id)
                self.partial.pop((station, rid), None)
        for kind, payload in messages:
            self.counters["replayed"] += 1
            try:
                outcomes += self._message(kind, key, station, payload, replayed=True)
            except Exception:
                log.exception("handling a message of a run fetched from station %s failed; it is dropped", station)
                self.rejected["internal"] += 1
        return outcomes

    def _repaired(self, repair: Repair, got: Fetched) -> list[Outcome]:
        outcomes = self._replayed(repair.station, got.messages) if got.messages is not None else []
        if got.messages is not None:
            log.info("run %s of station %s: its station sent %d message(s) for what the run lacked",
                     repair.run_id, repair.station, len(got.messages))
        answered = got.messages is not None or got.answered
        return outcomes + self.assembler.repair_answered(repair.station, repair.run_id, answered, got.reason)

    def _handle(self, kind: str, sample: zenoh.Sample) -> list[Outcome]:
        key = str(sample.key_expr)
        station = station_of(key)
        if station is None:
            self._reject(kind, key, "not a station key")
            return []
        if kind == "alive":
            alive = sample.kind != zenoh.SampleKind.DELETE
            if alive:
                self._came(station)
            else:
                self._left(station)
            if self._on_station is not None:
                self._on_station(station, alive)
            return []
        return self._message(kind, key, station, sample.payload.to_bytes())

    def _left(self, station: str) -> None:
        self.presence.left(station)
        if runs := self.assembler.station_lost(station):  # a router restart or a hiccup looks the same at first
            log.info("station %s left the bus; its run(s) %s wait %g s (rejoin_grace_s) for it to come back", station,
                     ", ".join(runs), self.config.rejoin_grace_s)
        else:
            log.info("station %s left the bus", station)

    def _came(self, station: str) -> None:
        back = self.presence.came(station)
        runs = self.assembler.station_back(station) if back else []
        if runs:
            log.info("station %s is back on the bus; its run(s) %s go on (what they missed is asked of its retention)",
                     station, ", ".join(runs))
        else:
            log.info("station %s is back on the bus" if back else "station %s is on the bus", station)

    def _wanted(self, station: str, run_id: str, replayed: bool, starts: bool = False) -> bool:
        if replayed:  # fetched for this solver; a run that ended here is not taken again
            return not self.assembler.finished(station, run_id)
        if self._accept is None or self.assembler.knows(station, run_id):
            return True
        if self._accept(station, run_id):
            if not starts:  # taken up in the middle: what came before is at the station
                self.partial[(station, run_id)] = None
                while len(self.partial) > 10_000:
                    self.partial.popitem(last=False)
                if self._on_partial is not None:
                    self._on_partial(station, run_id)
            return True
        self.counters["not_owned"] += 1
        return False

    def _message(self, kind: str, key: str, station: str, payload: bytes, replayed: bool = False) -> list[Outcome]:
        if kind not in ("samples", "events"):
            self._reject(kind, key, f"unknown message kind {kind!r}")
            return []
        if kind == "samples":
            try:
                header, seq, data = decode_block(payload)
            except DataError as exc:
                self._reject(kind, key, str(exc))
                return []
            if header.station != station:
                self._reject(kind, key, f"block of station {header.station!r} published under station {station!r}")
                return []
            if not self._wanted(station, header.run_id, replayed):
                return []
            return self.assembler.on_block(station, header, seq, data)
        try:
            event = EVENT.validate_json(payload)
        except ValidationError as exc:
            first = exc.errors()[0]
            self._reject(kind, key, f"invalid event: {first['msg']} at {'.'.join(map(str, first['loc']))}")
            return []
        if isinstance(event, RunVerified):  # comes after the fit: the service's (it holds the run's records)
            if self._on_verified is not None:
                try:
                    self._on_verified(station, event, replayed)
                except Exception:  # a bug downstream must not stop the intake
                    log.exception("handling the verification of run %s of station %s failed", event.run_id, station)
            return []
        if isinstance(event, RunAborted) and self.assembler.finished(station, event.run_id):
            if self._on_aborted is not None:  # after its fit: the verification it will not send
                try:
                    self._on_aborted(station, event)
                except Exception:  # a bug downstream must not stop the intake
                    log.exception("handling the abort of run %s of station %s failed", event.run_id, station)
            return []
        if not self._wanted(station, event.run_id, replayed, isinstance(event, RunStarted)):
            return []
        if isinstance(event, RunStarted) and event.station == station and self._on_started is not None:
            try:
                self._on_started(event)
            except Exception:  # a bug downstream must not stop the intake
                log.exception("preparing for run %s of station %s failed", event.run_id, station)
        return self.assembler.on_event(station, event)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._queue.put(_STOP)  # blocks at most while the worker drains a full queue
        self._worker.join(timeout=5)
