"""The results service: stores each unit's record (acknowledged) and answers look-ups over the bus.

Zenoh runs a queryable's callbacks one after another, so a callback that plots (about 0.75 s per unit)
or fsyncs makes every other store request wait behind it. Here the callbacks only queue the query:

    store query --> [requests] --> intake thread: validate; plots to the process pool (bounded in flight)
                --> [writes] --> writer thread: store (files fsynced, renamed), then the acknowledgement
    latest query --> [look-ups, bounded] --> look-up thread

At most ``queue_size`` store requests are accepted and not yet answered; one more is answered at once
with an error saying the service is busy, which the solver retries like no answer. A record is
acknowledged only once it is durably stored; a query not answered before the service stops is simply
retried by the solver (its spool keeps the record).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import threading
from collections import Counter
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.results.store import ResultStore, StoreClosedError
from shared.bus import BusConfig
from shared.errors import DataError
from shared.serials import check_serial
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON
from shared.wire.results import StoreAck, StoreRequest

log = logging.getLogger("linecal.results")

#: Look-ups waiting to be answered; beyond that a look-up is answered "busy".
LOOKUP_QUEUE = 64


class ResultsConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    line: str = "line"
    out: Path = Path("linecal-results")
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    plots: bool = True
    #: Field magnitudes drawn as "known magnitude" in the plots (the solver's settings).
    accel_field: float = Field(default=9.81, gt=0)
    mag_field: float = Field(default=1.0, gt=0)
    #: Worker processes drawing plots (0: one per CPU core).
    plot_processes: int = Field(default=0, ge=0)
    #: Store requests accepted and not yet answered; one more is answered "busy" (the solver retries it).
    queue_size: int = Field(default=256, ge=1)


def _plot_worker_pid() -> int:
    """Run in a plot worker once at start: imports matplotlib there, says which process it is."""
    import services.results.plots  # noqa: F401

    return os.getpid()


@dataclass
class _Job:
    query: zenoh.Query | None
    request: StoreRequest
    plots: Future[dict[str, bytes]] | None = None
    done: threading.Event | None = None
    ack: StoreAck | None = None


class ResultsService:
    def __init__(self, session: zenoh.Session, config: ResultsConfig) -> None:
        self.config = config
        self.keys = LineKeys(config.line)
        self.store = ResultStore(config.out)
        self.counters: Counter[str] = Counter()
        self._capacity = threading.BoundedSemaphore(config.queue_size)  # accepted, not yet answered
        self._requests: queue.Queue[tuple[zenoh.Query, bytes] | None] = queue.Queue()
        self._lookups: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=LOOKUP_QUEUE)
        self._writes: queue.Queue[_Job | None] = queue.Queue()  # bounded by the capacity upstream
        self._pool: ProcessPoolExecutor | None = None
        self.plot_pids: set[int] = set()
        n_plot = config.plot_processes or os.cpu_count() or 1
        self._plot_slots = threading.BoundedSemaphore(2 * n_plot)  # plots in flight: the pool never queues many
        if config.plots:
            # spawn, not fork: this process runs Zenoh's threads
            self._pool = ProcessPoolExecutor(max_workers=n_plot, mp_context=multiprocessing.get_context("spawn"))
            for _ in range(n_plot):
                self._pool.submit(_plot_worker_pid).add_done_callback(self._note_pid)
        self._threads = [threading.Thread(target=target, name=f"results {name}", daemon=True)
                         for target, name in ((self._intake, "intake"), (self._writer, "writer"),
                                              (self._answer_lookups, "look-ups"))]
        for t in self._threads:
            t.start()
        self._entities: list[Any] = [
            session.declare_queryable(self.keys.results_store, self._on_store),
            session.declare_queryable(self.keys.results_latest_all, self._on_latest),
            session.liveliness().declare_token(self.keys.results_alive),
        ]
        log.info("results service ready: line %s, writing to %s", config.line, self.store.out)

    def _note_pid(self, fut: Future[int]) -> None:
        with suppress(Exception):
            self.plot_pids.add(fut.result())

    # -- callbacks: queue and return -----------------------------------------------------------------
    def _on_store(self, query: zenoh.Query) -> None:
        if not self._capacity.acquire(blocking=False):
            self.counters["busy"] += 1
            self._reply_err(query, f"results service busy ({self.config.queue_size} store requests waiting); retry")
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._requests.put((query, payload))

    def _on_latest(self, query: zenoh.Query) -> None:
        try:
            self._lookups.put_nowait(query)
        except queue.Full:
            query.reply_err(b"results service busy with look-ups; retry")

    # -- store pipeline ------------------------------------------------------------------------------
    def _intake(self) -> None:
        while (item := self._requests.get()) is not None:
            query, payload = item
            try:
                request = StoreRequest.model_validate_json(payload)
            except ValidationError as exc:
                self.counters["rejected"] += 1
                reason = exc.errors(include_url=False)[0]["msg"]
                log.warning("rejected a store request on %s: %s", query.key_expr, reason)
                self._reply(query, StoreAck(unit_serial="?", run_id="?", status="rejected",
                                            reason=f"invalid store request: {reason}"))
                self._capacity.release()
                continue
            self._writes.put(self._start(_Job(query, request)))

    def _start(self, job: _Job) -> _Job:
        """Hand the job's plots to the pool (waiting for a free slot), unless they are not needed."""
        rec = job.request.record
        if self._pool is None or self._already_stored(rec.unit_serial, rec.run_id):
            return job
        self._plot_slots.acquire()
        try:
            from services.results.plots import unit_plots

            job.plots = self._pool.submit(unit_plots, rec, job.request.files, self.config.accel_field,
                                          self.config.mag_field)
        except RuntimeError:  # the pool is shut down: the service is closing
            self._plot_slots.release()
        return job

    def _already_stored(self, serial: str, run_id: str) -> bool:
        try:
            return self.store.has(serial, run_id)
        except DataError:
            return False  # refused later, with the reason

    def _writer(self) -> None:
        while (job := self._writes.get()) is not None:
            files = self._plots_of(job)
            try:
                ack = self._store(job.request, files)
            except StoreClosedError:
                ack = None  # not answered: the solver keeps the record and sends it again
            except OSError as exc:  # the disk: not the record's fault, the solver retries
                log.error("storing %s failed: %s", job.request.record.unit_serial, exc)
                ack = None
            job.ack = ack
            if job.query is not None:
                if ack is not None:
                    self._reply(job.query, ack)
                else:
                    with suppress(zenoh.ZError):
                        job.query.drop()
                self._capacity.release()
            if job.done is not None:
                job.done.set()

    def _plots_of(self, job: _Job) -> dict[str, bytes]:
        if job.plots is None:
            return {}
        try:
            return job.plots.result()
        except Exception as exc:  # a plot is not worth losing the record for
            self.counters["plot_errors"] += 1
            rec = job.request.record
            log.error("plots of %s %s failed, stored without them: %s", rec.unit_serial, rec.run_id, exc)
            return {}
        finally:
            self._plot_slots.release()

    def _store(self, request: StoreRequest, plots: dict[str, bytes]) -> StoreAck:
        rec = request.record
        try:
            files = {name: text.encode() for name, text in request.files.items()}
            files.update(plots)
            written, path = self.store.store(rec, files)
        except DataError as exc:
            self.counters["rejected"] += 1
            log.warning("rejected the record of unit %r run %r: %s", rec.unit_serial, rec.run_id, exc)
            return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="rejected", reason=str(exc))
        self.counters["stored" if written else "duplicates"] += 1
        if written:
            log.info("stored %s %s (%s) in %s", rec.unit_serial, rec.run_id, rec.verdict.value, path)
        return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="stored" if written else "duplicate",
                        path=str(path))

    def handle(self, request: StoreRequest, timeout_s: float = 60.0) -> StoreAck:
        """Store one record through the same pipeline and wait for its acknowledgement (not from a callback)."""
        job = self._start(_Job(None, request, done=threading.Event()))
        assert job.done is not None
        self._writes.put(job)
        if not job.done.wait(timeout_s) or job.ack is None:
            raise StoreClosedError("the results service did not store the record (closing, or the disk failed)")
        return job.ack

    @staticmethod
    def _reply(query: zenoh.Query, ack: StoreAck) -> None:
        with suppress(zenoh.ZError):  # the requester may have given up
            query.reply(query.key_expr, ack.model_dump_json().encode(), encoding=zenoh.Encoding(ENCODING_JSON))
        with suppress(zenoh.ZError):
            query.drop()  # the answer is complete: the requester need not wait for its timeout

    # -- look-ups ------------------------------------------------------------------------------------
    def _answer_lookups(self) -> None:
        while (query := self._lookups.get()) is not None:
            serial = str(query.key_expr).rsplit("/", 1)[-1]
            try:
                found = self.store.latest_file(check_serial(serial))
            except (DataError, StoreClosedError) as exc:
                self._reply_err(query, str(exc))
                continue
            if found is None:
                self._reply_err(query, f"no calibration of unit {serial!r} is stored on line {self.config.line!r}")
                continue
            record, path = found
            with suppress(zenoh.ZError):
                # the line's own key: a query may have named the line with a wildcard
                query.reply(self.keys.results_latest(serial), record.model_dump_json().encode(),
                            encoding=zenoh.Encoding(ENCODING_JSON), attachment=str(path).encode())
            with suppress(zenoh.ZError):
                query.drop()

    @staticmethod
    def _reply_err(query: zenoh.Query, text: str) -> None:
        with suppress(zenoh.ZError):
            query.reply_err(text.encode())
        with suppress(zenoh.ZError):
            query.drop()

    def close(self) -> None:
        for e in self._entities:
            with suppress(zenoh.ZError):
                e.undeclare()
        for q in (self._requests, self._lookups):
            while True:  # requests not started are not answered: the solver sends them again
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    with suppress(zenoh.ZError):
                        (item[0] if isinstance(item, tuple) else item).drop()
            q.put(None)
        self._threads[0].join(timeout=10)
        self._writes.put(None)
        for t in self._threads[1:]:
            t.join(timeout=30)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self.store.close()
