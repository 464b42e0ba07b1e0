"""Hands each unit's record to the results service and retries until it is acknowledged.

Pending records can be spooled to a directory (one JSON file each, written atomically, removed on
acknowledgement) so a solver restart loses nothing; they are sent again when it starts. The file name is
``<run id>.<unit serial>.json``: a record whose serial or run id breaks the rule of ``shared.serials``
is refused at once (counted as rejected, logged with its run and slot), so no name built from it can
leave the spool or be lost after a restart. Several records are in flight at once (``max_in_flight``),
so the results service can draw the plots of many units in parallel. Each record backs off on its own
and a record that was not acknowledged goes to the back of the line: one failing record never holds up
the others. A record submitted again while it waits (a run fetched again after a restart) is sent once;
whoever submitted it hears the acknowledgement (``on_ack``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from pydantic import ValidationError

from shared.atomic import write_text_atomic
from shared.errors import ConfigError, DataError
from shared.logtext import LOGGED_REASON, printable
from shared.serials import check_run_id, check_serial
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck, StoreRequest

log = logging.getLogger("linecal.solver")


#: Told the results service's final word on a record (or a refusal made here: status ``rejected``).
AckCallback = Callable[[StoreRequest, StoreAck], None]


@dataclass
class _Item:
    req: StoreRequest
    #: Monotonic time before which the record is not sent again, and the wait after its next failure.
    not_before: float = 0.0
    backoff_s: float = 0.2
    waiters: list[AckCallback] = field(default_factory=list)


def _key(req: StoreRequest) -> tuple[str, str]:
    return req.record.run_id, req.record.unit_serial


def spool_name(req: StoreRequest) -> str:
    """The spool file name of a record; ``DataError`` if its serial or run id cannot name a file."""
    rec = req.record
    return f"{check_run_id(rec.run_id)}.{check_serial(rec.unit_serial)}.json"


class Delivery:
    def __init__(self, session: zenoh.Session, line: str, spool: Path | None = None, timeout_s: float = 30.0,
                 max_backoff_s: float = 5.0, max_in_flight: int = 8) -> None:
        self._session = session
        self._key = LineKeys(line).results_store
        self._spool = spool
        self._timeout_s = timeout_s
        self._max_backoff_s = max_backoff_s
        self._pending: deque[_Item] = deque()
        #: Every record not yet acknowledged (queued or in flight), by run id and unit serial.
        self._items: dict[tuple[str, str], _Item] = {}
        self._in_flight = 0
        self._cv = threading.Condition()
        self._stop = False
        self.counters = {"sent": 0, "acked": 0, "retries": 0, "rejected": 0, "resubmitted": 0}
        #: Queue-to-acknowledgement times of the latest records (bounded: the service runs for months).
        self.latency_s: deque[float] = deque(maxlen=10_000)
        self._queued_at: dict[tuple[str, str], float] = {}
        if spool is not None:
            try:
                spool.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ConfigError(f"cannot create the solver's spool directory {spool}: {exc.strerror}; set `spool` "
                                  "to a writable directory (or run with --state-dir DIR)") from exc
            for f in sorted(spool.glob("*.json")):
                try:
                    req = StoreRequest.model_validate_json(f.read_bytes())
                    spool_name(req)
                except ValidationError as exc:
                    log.error("spooled record %s is unreadable, left in place: %s", f, exc.errors()[0]["msg"])
                except DataError as exc:
                    log.error("spooled record %s is left in place, not delivered: %s", f, exc)
                else:
                    self._enqueue(_Item(req))
            if self._pending:
                log.info("%d record(s) from the spool are waiting for the results service", len(self._pending))
        self._threads = [threading.Thread(target=self._run, name=f"solver delivery {i}", daemon=True)
                         for i in range(max(1, max_in_flight))]
        for t in self._threads:
            t.start()

    def _spool_file(self, req: StoreRequest) -> Path | None:
        if self._spool is None:
            return None
        return self._spool / spool_name(req)

    def _enqueue(self, item: _Item) -> None:
        k = _key(item.req)
        if k not in self._items:  # two spool files cannot hold one key; be safe all the same
            self._items[k] = item
            self._pending.append(item)

    def submit(self, req: StoreRequest, queued_at: float | None = None, on_ack: AckCallback | None = None) -> bool:
        """Queue a record for the results service; ``on_ack`` hears its acknowledgement. False (counted as
        rejected, ``on_ack`` told at once) when its serial or run id breaks the serial rule: the results
        service could never store it. A record already waiting is not queued twice."""
        rec = req.record
        try:
            name = spool_name(req)
        except DataError as exc:
            log.error("record of station %s run %r slot %d refused, not delivered: %s", rec.station, rec.run_id,
                      rec.slot, exc)
            with self._cv:
                self.counters["rejected"] += 1
                self._cv.notify_all()
            if on_ack is not None:
                on_ack(req, StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="rejected",
                                     reason=str(exc)))
            return False
        with self._cv:
            waiting = self._items.get(_key(req))
            if waiting is not None:
                self.counters["resubmitted"] += 1
                if on_ack is not None:
                    waiting.waiters.append(on_ack)
                return True
        if self._spool is not None:
            write_text_atomic(self._spool / name, req.model_dump_json())
        with self._cv:
            self._queued_at[(rec.run_id, rec.unit_serial)] = queued_at or time.monotonic()
            self._enqueue(_Item(req, waiters=[on_ack] if on_ack is not None else []))
            self._cv.notify_all()
        return True

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` holds (checked at every send, retry and acknowledgement)."""
        with self._cv:
            return self._cv.wait_for(predicate, timeout_s)

    @property
    def pending(self) -> int:
        """Records not yet acknowledged: queued or in flight."""
        with self._cv:
            return len(self._pending) + self._in_flight

    def _send(self, req: StoreRequest) -> StoreAck | None:
        with self._cv:
            self.counters["sent"] += 1
        try:
            replies = self._session.get(self._key, payload=req.model_dump_json().encode(), timeout=self._timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    return StoreAck.model_validate_json(reply.ok.payload.to_bytes())
                if reply.err is not None:  # e.g. its disk is full: retried like no answer, and said why
                    log.warning("results service could not store %s (kept, retried): %s", req.record.unit_serial,
                                reply.err.payload.to_string())
        except (zenoh.ZError, ValidationError) as exc:
            log.warning("store request for %s failed: %s", req.record.unit_serial, exc)
        return None

    def _next(self) -> _Item | None:
        """The first record due, taken off the line; None at stop. Called with the lock held."""
        while not self._stop:
            now = time.monotonic()
            for item in self._pending:
                if item.not_before <= now:
                    self._pending.remove(item)
                    self._in_flight += 1
                    return item
            due = min((i.not_before for i in self._pending), default=None)
            self._cv.wait(None if due is None else max(0.0, due - now))
        return None

    def _run(self) -> None:
        while True:
            with self._cv:
                item = self._next()
            if item is None:
                return
            req = item.req
            ack = self._send(req)
            if ack is None:
                with self._cv:
                    item.not_before = time.monotonic() + item.backoff_s
                    item.backoff_s = min(item.backoff_s * 2, self._max_backoff_s)
                    self._pending.append(item)  # behind the others: they are not held up by this one
                    self._in_flight -= 1
                    self.counters["retries"] += 1
                    self._cv.notify_all()
                if item.backoff_s >= self._max_backoff_s:
                    log.warning("results service does not acknowledge %s of run %s; %d record(s) waiting, retrying",
                                req.record.unit_serial, req.record.run_id, self.pending)
                continue
            f = self._spool_file(req)
            if f is not None:
                f.unlink(missing_ok=True)
            if ack.status == "rejected":
                log.error("results service rejected %s %s: %s", req.record.unit_serial, req.record.run_id,
                          printable(ack.reason, LOGGED_REASON))
            with self._cv:
                self._in_flight -= 1
                self._items.pop(_key(req), None)
                t0 = self._queued_at.pop((req.record.run_id, req.record.unit_serial), None)
                if t0 is not None:
                    self.latency_s.append(time.monotonic() - t0)
                self.counters["rejected" if ack.status == "rejected" else "acked"] += 1
                waiters = list(item.waiters)
                self._cv.notify_all()
            for tell in waiters:
                try:
                    tell(req, ack)
                except Exception:  # a listener's bug must not stop the delivery
                    log.exception("handling the acknowledgement of %s failed", req.record.unit_serial)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        deadline = time.monotonic() + 5
        for t in self._threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
