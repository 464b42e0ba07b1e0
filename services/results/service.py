"""The results service: stores each unit's record (acknowledged) and answers look-ups over the bus.

Zenoh runs a queryable's callbacks one after another, so a callback that plots (about 0.75 s per unit)
or fsyncs makes every other store request wait behind it. Here the callbacks only queue the query:

    store query  --> [requests] --> writer thread: validate, store the record and its datasets (fsynced,
                                    renamed into place), acknowledge --> [plots] --> plotter thread
                                    --> process pool: draws the unit's plots from its stored files
    latest query --> [look-ups] --> look-up thread

A record is acknowledged as soon as it is durably stored, so units finishing together never wait for
each other's plots; the plots follow, drawn in worker processes (``plot_processes``, see
``services.results.plotting``) from the files on disk. Until they are written the unit directory holds a
``.plots-pending`` mark, so plots interrupted by a stop, or refused by a full disk, are drawn later. Queues
are bounded: at most ``queue_size`` store requests are accepted and not yet answered (one more is answered
at once "busy", which the solver retries like no answer), at most ``queue_size`` units wait for plots in
memory (beyond that their marks on disk are found by a rescan), and twice ``plot_processes`` plots are in
flight.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
from collections import Counter
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from pydantic import Field, ValidationError, field_validator
from pydantic_core import PydanticCustomError

from services.metrics.config import MetricsConfig
from services.metrics.endpoint import MetricsEndpoint
from services.metrics.health import bus_problems
from services.results.database import DatabaseError, check_url
from services.results.mes_config import MesConfig
from services.results.mes_push import MesPusher
from services.results.metrics import ResultsMetrics
from services.results.plotting import Plotter
from services.results.store import ResultStore, StoreClosedError, StoreWriteError
from shared.bus import BusConfig
from shared.errors import ConfigError, DataError
from shared.fileconfig import SECRET_ERROR
from shared.frozen import Frozen
from shared.serials import check_serial
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON
from shared.wire.results import StoreAck, StoreRequest

log = logging.getLogger("linecal.results")

#: Look-ups waiting to be answered; beyond that a look-up is answered "busy".
LOOKUP_QUEUE = 64


class ResultsConfig(Frozen):
    line: str = "line"
    out: Path = Path("linecal-results")
    #: The plant's record database (``postgresql://USER@HOST:PORT/DBNAME``), which the results services of several
    #: lines share; None: the SQLite index in ``out``. The files stay in ``out`` either way.
    database: str | None = None
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    plots: bool = True
    #: Field magnitudes drawn as "known magnitude" in the plots (the solver's settings).
    accel_field: float = Field(default=9.81, gt=0)
    mag_field: float = Field(default=1.0, gt=0)
    #: Worker processes drawing plots (0: one per CPU core).
    plot_processes: int = Field(default=0, ge=0)
    #: Store requests accepted and not yet answered; one more is answered "busy" (the solver retries it).
    queue_size: int = Field(default=256, ge=1)
    #: On stop, how long to wait for plots still to be drawn (the rest are drawn at the next start).
    stop_plots_s: float = Field(default=30.0, ge=0)
    #: How often plots that a full disk refused are tried again (and after every record stored).
    plot_retry_s: float = Field(default=10.0, gt=0)
    #: A store request's largest payload; a larger one is refused in the callback, before it is queued (a
    #: real unit's record and datasets take well under 1 MiB; queue_size such requests are held in memory).
    max_request_bytes: int = Field(default=16 * 1024 * 1024, ge=1)
    #: The line's public record key (``record-signing.pub`` from ``linecal deploy certs``): what ``linecal
    #: results verify --config`` checks every record's signature against (``--public-key`` overrides it).
    record_public_key_file: Path | None = None
    #: The service's Prometheus metrics and health endpoints (off unless the file turns them on).
    metrics: MetricsConfig = MetricsConfig()
    #: Push every filed record to the plant's MES (``services.results.mes_push``); None: no hand-off.
    mes: MesConfig | None = None

    @field_validator("database")
    @classmethod
    def _database(cls, url: str | None) -> str | None:
        try:
            return None if url is None else check_url(url)
        except ValueError as exc:  # a secret: the message names the URL without its password, the input is not shown
            raise PydanticCustomError(SECRET_ERROR, str(exc)) from None


@dataclass
class _Job:
    query: zenoh.Query | None
    payload: bytes = b""
    request: StoreRequest | None = None
    done: threading.Event | None = None
    ack: StoreAck | None = None
    error: str = ""  # not stored, for a reason the requester is told (it keeps the record and retries)


class ResultsService:
    """``failed`` is set when the service cannot go on by itself (its directory became read-only, the index
    is damaged, a thread died); ``failure`` says why. ``linecal results`` then exits non-zero."""

    def __init__(self, session: zenoh.Session, config: ResultsConfig) -> None:
        self.config = config
        self.keys = LineKeys(config.line)
        self.failed = threading.Event()
        self.failure = ""
        self._fatal_lock = threading.Lock()
        self._on_fatal: list[Callable[[], None]] = []
        self.store = ResultStore(config.out, database=config.database, line=config.line)
        try:
            swept = self.store.sweep_temporaries()
        except BaseException:
            self.store.close()
            raise
        if swept:
            log.warning("removed %d temporary file(s) or folder(s) a stopped writer left: %s", len(swept),
                        ", ".join(str(p.relative_to(self.store.out)) for p in swept[:5])
                        + (", ..." if len(swept) > 5 else ""))
        self.counters: Counter[str] = Counter()
        self._session = session
        self.metrics = ResultsMetrics(self)
        try:
            self.mes = MesPusher(config.mes, self.store.out) if config.mes is not None else None
        except OSError as exc:
            self.store.close()
            raise ConfigError(f"the MES outbox or dead-letter folder cannot be made ({exc}); check the owner and "
                              "mount of the [mes] folders (outbox_dir, dead_letter_dir) of the results file") from exc
        self._capacity = threading.BoundedSemaphore(config.queue_size)  # store requests accepted, not answered
        self._requests: queue.Queue[_Job | None] = queue.Queue()  # bounded by the capacity
        self._lookups: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=LOOKUP_QUEUE)
        n_plot = config.plot_processes or os.cpu_count() or 1
        self.plotter = Plotter(self.store, self.counters, processes=n_plot, queue_size=config.queue_size,
                               accel_field=config.accel_field, mag_field=config.mag_field,
                               retry_s=config.plot_retry_s) if config.plots else None
        self._threads = [threading.Thread(target=t, name=f"results {name}", daemon=True)
                         for t, name in ((self._writer, "writer"), (self._answer_lookups, "look-ups"))]
        for t in self._threads:
            t.start()
        self._entities: list[Any] = [
            session.declare_queryable(self.keys.results_store, self._on_store),
            session.declare_queryable(self.keys.results_latest_all, self._on_latest),
            session.liveliness().declare_token(self.keys.results_alive),
        ]
        self.endpoint: MetricsEndpoint | None = None
        if config.metrics.enabled:
            try:
                self.endpoint = MetricsEndpoint(config.metrics, self.metrics.registry, lambda: self.failure,
                                                self._not_ready, "results service")
            except BaseException:
                self.close()  # its port is taken: nothing of it stays on the line
                raise
        log.info("results service ready: line %s, writing to %s", config.line, self.store.out)

    def _not_ready(self) -> list[str]:
        """What keeps the service from filing now (its ``/readyz``)."""
        out = [f"it cannot go on: {self.failure}"] if self.failed.is_set() else []
        if not os.access(self.store.out, os.W_OK | os.X_OK):
            out.append(f"its results directory {self.store.out} is not writable")
        if self.store.index_problem:
            out.append(f"its index cannot take records: {self.store.index_problem}")
        if not all(t.is_alive() for t in self._threads):
            out.append("a thread of it ended")
        return out + bus_problems(self._session)

    def requests_waiting(self) -> int:
        return self._requests.qsize()

    def lookups_waiting(self) -> int:
        return self._lookups.qsize()

    @property
    def plot_pids(self) -> set[int]:
        """The plot worker processes' ids (none with plots off)."""
        return self.plotter.pids if self.plotter is not None else set()

    def _fail(self, reason: str) -> None:
        """The service cannot go on by itself: say why once, and let its command exit non-zero."""
        with self._fatal_lock:
            if self.failed.is_set():
                return
            self.failure = reason
            log.error("results service cannot go on: %s", reason)
            self.failed.set()
            callbacks = list(self._on_fatal)
        for callback in callbacks:
            callback()

    @property
    def fatal_reason(self) -> str:
        """Why the service cannot go on ("" while it can)."""
        return self.failure

    def on_fatal(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` once the service cannot go on (at once if it already cannot)."""
        with self._fatal_lock:
            if not self.failed.is_set():
                self._on_fatal.append(callback)
                return
        callback()

    # -- callbacks: queue and return (nothing may escape them: Zenoh would print a traceback, the
    # -- requester would wait for its timeout) ---------------------------------------------------------
    def _on_store(self, query: zenoh.Query) -> None:
        try:
            size = len(query.payload) if query.payload is not None else 0
            if size > self.config.max_request_bytes:
                self.counters["rejected"] += 1
                log.warning("refused a store request of %d bytes (at most %d)", size, self.config.max_request_bytes)
                _reply_err(query, f"store request refused: {size} bytes, at most {self.config.max_request_bytes} "
                                  "(max_request_bytes of the results service)")
                return
            if self.failed.is_set():
                _reply_err(query, f"results service failed, not storing: {self.failure}")
                return
            if not self._capacity.acquire(blocking=False):
                self.counters["busy"] += 1
                _reply_err(query, f"results service busy ({self.config.queue_size} store requests waiting); retry")
                return
        except Exception as exc:  # answered, never raised into Zenoh
            log.error("store request not accepted: %s", exc)
            _reply_err(query, f"results service could not accept the store request: {exc}")
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self._requests.put(_Job(query, payload))
        except Exception as exc:
            self._capacity.release()
            log.error("store request not accepted: %s", exc)
            _reply_err(query, f"results service could not accept the store request: {exc}")

    def _on_latest(self, query: zenoh.Query) -> None:
        try:
            self._lookups.put_nowait(query)
        except queue.Full:
            _reply_err(query, "results service busy with look-ups; retry")
        except Exception as exc:  # answered, never raised into Zenoh
            _reply_err(query, f"results service could not accept the look-up: {exc}")

    # -- records -------------------------------------------------------------------------------------
    def _writer(self) -> None:
        while (job := self._requests.get()) is not None:
            try:
                job.ack = self._handle(job)
            except Exception as exc:  # a bug must not end the writer with requests waiting
                self.counters["errors"] += 1
                job.error = f"results service failed storing the record: {type(exc).__name__}: {exc}"
                log.exception("storing a record failed")
            finally:
                if job.query is not None:
                    if job.ack is not None:
                        _reply(job.query, job.ack)
                    elif job.error:  # not stored: the solver keeps the record, logs why and sends it again
                        _reply_err(job.query, job.error)
                    else:  # closing: not answered, the solver sends it again
                        with suppress(zenoh.ZError):
                            job.query.drop()
                    self._capacity.release()
                if job.done is not None:
                    job.done.set()

    def _handle(self, job: _Job) -> StoreAck | None:
        request = job.request
        if request is None:
            try:
                request = StoreRequest.model_validate_json(job.payload)
            except ValidationError as exc:
                self.counters["rejected"] += 1
                reason = exc.errors(include_url=False)[0]["msg"]
                log.warning("rejected a store request: %s", reason)
                return StoreAck(unit_serial="?", run_id="?", status="rejected",
                                reason=f"invalid store request: {reason}")
        rec = request.record
        try:
            files = {name: text.encode() for name, text in request.files.items()}
            with self.metrics.store_seconds.time():
                written, path = self.store.store(rec, files, plots_pending=self.plotter is not None)
        except DataError as exc:
            self.counters["rejected"] += 1
            log.warning("rejected the record of unit %r run %r: %s", rec.unit_serial, rec.run_id, exc)
            return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="rejected", reason=str(exc))
        except StoreClosedError:
            return None
        except StoreWriteError as exc:  # the disk, not the record: the solver keeps it and retries
            self.counters["write_errors"] += 1
            job.error = str(exc)
            log.error("%s", exc)
            if exc.fatal:
                self._fail(str(exc))
            return None
        self.counters["stored" if written else "duplicates"] += 1
        if self.mes is not None:
            # filed first: the MES hears of records on file only. A duplicate is the solver sending again a
            # record whose acknowledgement it did not get (this service may have stopped between filing and
            # queueing the push): pushed again under the same id, which the MES keeps once
            self.mes.submit(rec)
        if written:
            log.info("stored %s %s (%s) in %s", rec.unit_serial, rec.run_id, rec.verdict.value, path)
            self.metrics.filed.labels(rec.verdict.value).inc()
            if self.plotter is not None:
                self.plotter.queue(path)
        return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="stored" if written else "duplicate",
                        path=str(path))

    def handle(self, request: StoreRequest, timeout_s: float = 60.0) -> StoreAck:
        """Store one record through the same pipeline and wait for its acknowledgement (not from a callback)."""
        job = _Job(None, request=request, done=threading.Event())
        assert job.done is not None
        self._requests.put(job)
        if not job.done.wait(timeout_s) or job.ack is None:
            raise StoreClosedError("the results service did not store the record (closing, or the disk failed)")
        return job.ack

    # -- plots ---------------------------------------------------------------------------------------
    def wait_plots(self, timeout_s: float, space_ok: bool = False) -> bool:
        """Block until every plot queued so far is drawn or given up (``space_ok``: or waits for space on the
        results disk); False on timeout. True at once with plots off."""
        return self.plotter is None or self.plotter.wait(timeout_s, space_ok)

    # -- look-ups ------------------------------------------------------------------------------------
    def _answer_lookups(self) -> None:
        while (query := self._lookups.get()) is not None:
            serial = str(query.key_expr).rsplit("/", 1)[-1]
            try:
                found = self.store.latest_file(check_serial(serial))
            except (DataError, DatabaseError, StoreClosedError) as exc:
                _reply_err(query, str(exc))
                continue
            except Exception as exc:  # answered; the next look-up may well succeed
                log.exception("look-up of %r failed", serial)
                _reply_err(query, f"results service failed looking up {serial!r}: {type(exc).__name__}: {exc}")
                continue
            if found is None:
                _reply_err(query, f"no calibration of unit {serial!r} is stored on line {self.config.line!r}")
                continue
            record, path = found
            with suppress(zenoh.ZError):
                # the line's own key: a query may have named the line with a wildcard
                query.reply(self.keys.results_latest(serial), record.model_dump_json().encode(),
                            encoding=zenoh.Encoding(ENCODING_JSON), attachment=str(path).encode())
            with suppress(zenoh.ZError):
                query.drop()

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()
        for e in self._entities:
            with suppress(zenoh.ZError):
                e.undeclare()
        self._lookups.put(None)
        self._requests.put(None)  # after what is queued: accepted requests are stored and answered
        for t in self._threads:
            t.join(timeout=60)
        if self.plotter is not None:
            self.plotter.close(self.config.stop_plots_s)
        if self.mes is not None:
            self.mes.close()
        self.store.close()


def _reply(query: zenoh.Query, ack: StoreAck) -> None:
    with suppress(zenoh.ZError):  # the requester may have given up
        query.reply(query.key_expr, ack.model_dump_json().encode(), encoding=zenoh.Encoding(ENCODING_JSON))
    with suppress(zenoh.ZError):
        query.drop()  # the answer is complete: the requester need not wait for its timeout


def _reply_err(query: zenoh.Query, text: str) -> None:
    with suppress(zenoh.ZError):
        query.reply_err(text.encode())
    with suppress(zenoh.ZError):
        query.drop()
