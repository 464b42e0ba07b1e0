"""The solver's ears: every station's events and sample blocks, validated, into the run assembler.

Zenoh delivers on its own threads; messages go through a queue to one worker so the assembler needs no
locks. A message that fails validation is logged with its key and reason, counted, and dropped: it never
stops the service.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import Counter
from collections.abc import Callable

import zenoh
from pydantic import ValidationError

from services.solver.assembler import Outcome, RunAssembler
from shared.errors import DataError
from shared.wire.keys import LineKeys, station_of
from shared.wire.messages import EVENT
from shared.wire.samples import decode_block

log = logging.getLogger("linecal.solver")

_STOP = object()
#: Messages waiting for the worker; past this the newest are dropped and counted (their runs then fail for
#: lost blocks), so a flood cannot grow the solver without bound.
QUEUE_MAX = 20_000


class StationIntake:
    def __init__(self, session: zenoh.Session, line: str, on_outcome: Callable[[Outcome], None],
                 grace_s: float = 5.0) -> None:
        self.keys = LineKeys(line)
        self.assembler = RunAssembler(grace_s)
        self.rejected: Counter[str] = Counter()
        self.stations_alive: set[str] = set()
        self._on_outcome = on_outcome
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

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` holds (checked after every message the intake handles)."""
        with self._handled:
            return self._handled.wait_for(predicate, timeout_s)

    def _reject(self, kind: str, key: str, reason: str) -> None:
        self.rejected[kind] += 1
        log.warning("rejected a message on %s: %s", key, reason)

    def _work(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.25)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            outcomes: list[Outcome] = []
            if isinstance(item, tuple):
                try:
                    outcomes = self._handle(*item)
                except Exception:  # a message the assembler cannot digest must not stop the intake
                    log.exception("handling a message on %s failed; it is dropped", item[1].key_expr)
                    self.rejected["internal"] += 1
            outcomes += self.assembler.poll()
            with self._handled:
                self._handled.notify_all()
            for outcome in outcomes:
                try:
                    self._on_outcome(outcome)
                except Exception:  # a bug downstream must not stop the intake
                    log.exception("handling the outcome of run %s failed", getattr(outcome, "run_id", "?"))

    def _handle(self, kind: str, sample: zenoh.Sample) -> list[Outcome]:
        key = str(sample.key_expr)
        station = station_of(key)
        if station is None:
            self._reject(kind, key, "not a station key")
            return []
        if kind == "alive":
            if sample.kind == zenoh.SampleKind.DELETE:
                self.stations_alive.discard(station)
                lost = self.assembler.station_lost(station)
                (log.warning if lost else log.info)("station %s left the bus%s", station,
                                                    " during a run" if lost else "")
                return []
            self.stations_alive.add(station)
            log.info("station %s is on the bus", station)
            return []
        payload = sample.payload.to_bytes()
        if kind == "samples":
            try:
                header, seq, data = decode_block(payload)
            except DataError as exc:
                self._reject(kind, key, str(exc))
                return []
            if header.station != station:
                self._reject(kind, key, f"block of station {header.station!r} published under station {station!r}")
                return []
            return self.assembler.on_block(station, header, seq, data)
        try:
            event = EVENT.validate_json(payload)
        except ValidationError as exc:
            first = exc.errors()[0]
            self._reject(kind, key, f"invalid event: {first['msg']} at {'.'.join(map(str, first['loc']))}")
            return []
        return self.assembler.on_event(station, event)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._queue.put(_STOP)  # blocks at most while the worker drains a full queue
        self._worker.join(timeout=5)
