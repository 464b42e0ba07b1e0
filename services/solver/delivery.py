"""Hands each unit's record to the results service and retries until it is acknowledged.

Pending records can be spooled to a directory (one JSON file each, written atomically, removed on
acknowledgement) so a solver restart loses nothing; they are sent again when it starts. The file name is
``<run id>.<unit serial>.json``: a record whose serial or run id breaks the rule of ``shared.serials``
is refused at once (counted as rejected, logged with its run and slot), so no name built from it can
leave the spool or be lost after a restart. Several records are in flight at once (``max_in_flight``),
so the results service can draw the plots of many units in parallel.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import zenoh
from pydantic import ValidationError

from shared.atomic import write_text_atomic
from shared.errors import ConfigError, DataError
from shared.serials import check_run_id, check_serial
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck, StoreRequest

log = logging.getLogger("linecal.solver")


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
        self._pending: deque[StoreRequest] = deque()
        self._in_flight = 0
        self._cv = threading.Condition()
        self._stop = False
        self.counters = {"sent": 0, "acked": 0, "retries": 0, "rejected": 0}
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
                    self._pending.append(req)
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

    def submit(self, req: StoreRequest, queued_at: float | None = None) -> bool:
        """Queue a record for the results service; False (and counted as rejected) when its serial or run
        id breaks the serial rule: the results service could never store it."""
        rec = req.record
        try:
            name = spool_name(req)
        except DataError as exc:
            log.error("record of station %s run %r slot %d refused, not delivered: %s", rec.station, rec.run_id,
                      rec.slot, exc)
            with self._cv:
                self.counters["rejected"] += 1
                self._cv.notify_all()
            return False
        if self._spool is not None:
            write_text_atomic(self._spool / name, req.model_dump_json())
        with self._cv:
            self._queued_at[(rec.run_id, rec.unit_serial)] = queued_at or time.monotonic()
            self._pending.append(req)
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
                if reply.err is not None:  # e.g. the service is busy: retried like no answer
                    log.debug("store request for %s: %s", req.record.unit_serial, reply.err.payload.to_string())
        except (zenoh.ZError, ValidationError) as exc:
            log.warning("store request for %s failed: %s", req.record.unit_serial, exc)
        return None

    def _run(self) -> None:
        backoff = 0.2
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                req = self._pending.popleft()
                self._in_flight += 1
            ack = self._send(req)
            if ack is None:
                with self._cv:
                    self._pending.appendleft(req)  # first in line again
                    self._in_flight -= 1
                    self.counters["retries"] += 1
                    self._cv.notify_all()
                if backoff >= self._max_backoff_s / 2:
                    log.warning("results service does not acknowledge; %d record(s) waiting, retrying", self.pending)
                with self._cv:
                    if not self._stop:
                        self._cv.wait(backoff)
                backoff = min(backoff * 2, self._max_backoff_s)
                continue
            backoff = 0.2
            f = self._spool_file(req)
            if f is not None:
                f.unlink(missing_ok=True)
            if ack.status == "rejected":
                log.error("results service rejected %s %s: %s", req.record.unit_serial, req.record.run_id, ack.reason)
            with self._cv:
                self._in_flight -= 1
                t0 = self._queued_at.pop((req.record.run_id, req.record.unit_serial), None)
                if t0 is not None:
                    self.latency_s.append(time.monotonic() - t0)
                self.counters["rejected" if ack.status == "rejected" else "acked"] += 1
                self._cv.notify_all()

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        deadline = time.monotonic() + 5
        for t in self._threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
