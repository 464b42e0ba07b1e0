"""The solver service. Follows every station, batches fits across stations, hands each unit's record to
the results service, and reports every run's outcome on the bus: ``fitted`` when the records are handed
over, then the final word, ``filed`` once the results service acknowledged every unit, or ``failed``.

Several solvers may share a line, each with its own ``worker`` id: each run is fitted by the live solver
that rendezvous hashing names (``services.solver.ownership``); when a solver's token goes, the survivors
fetch the runs it owned from the stations.

Nothing is lost to a solver crash: a station keeps each run's messages until its final report
(``stations.retention``), and a solver that starts fetches the retained runs it owns and fits them, the
routine not running again. A record handed over twice (a run fetched again after a restart) is stored
once: the delivery sends a waiting record once, and the results store acknowledges a second request for
the same unit and run as ``duplicate``. An error the solver cannot recover from (its intake or batch
thread died, its bus session closed) sets ``fatal``: ``linecal solver`` then exits non-zero, so that the
service manager restarts it, instead of hanging with its token alive.

A run whose routine ends with a verification phase (``verify``) is held after its fit: the ``fitted``
report carries each passing (or unrated) unit's parameters, the station writes them into the units and
reads them back at the verification poses, and only its ``RunVerified`` (or ``verify_timeout_s`` without
it) adds the ``verify_*`` checks to the records (``services/calibration/verification.py``) and hands them
to the results service. A ``RunVerified`` that comes before the fit is done (a run fetched again, whose
replay holds it) is kept until the fit hands over.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.calibration.verification import VERIFICATION_FILE, verification_csv, verify_unit
from services.solver.assembler import Outcome, RunFailed, RunReady
from services.solver.delivery import Delivery
from services.solver.fitting import BatchFitter, FitSettings, UnitFit
from services.solver.intake import StationIntake
from services.solver.ownership import LiveSolvers
from shared.bus import BusConfig
from shared.calibration import gain_and_bias
from shared.errors import DataError
from shared.fileconfig import describe_validation_error
from shared.limits import Limits, Window
from shared.product import Product, load_product
from shared.records import CalibrationRecord, FitFailure, SensorCalibration, Verdict
from shared.version import __version__
from shared.wire.keys import LineKeys, solver_of
from shared.wire.messages import ENCODING_JSON, RunVerified, SlotVerification
from shared.wire.results import (
    RetainedRuns,
    RunReport,
    SensorParameters,
    StoreAck,
    StoreRequest,
    UnitParameters,
    UnitReport,
)

log = logging.getLogger("linecal.solver")


class SolverConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    line: str = "line"
    worker: str = "solver-1"
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    fit: FitSettings = FitSettings()
    #: A batch closes when this many units are waiting, or this long after its first unit arrived.
    batch_units: int = Field(default=64, ge=1)
    batch_window_s: float = Field(default=0.5, ge=0)
    #: How long a completed run may wait for lost sample blocks before it is failed.
    grace_s: float = Field(default=5.0, gt=0)
    #: Directory where records wait for the results service's acknowledgement (survives a restart).
    spool: Path | None = None
    #: Build the solvers for this many poses at start-up (the routine's static pose count).
    warm_poses: int = 45
    #: The line's default product (a product TOML file) for runs whose station names none; without it such
    #: runs are UNRATED, never PASS.
    product_file: Path | None = None
    #: How often the stations are asked for the runs they retain (besides at start and when a solver
    #: leaves): a run nobody filed is fetched, a final report a station missed is sent again.
    adopt_interval_s: float = Field(default=30.0, gt=0)
    #: How long a station may take to list its runs or replay one.
    fetch_timeout_s: float = Field(default=30.0, gt=0)
    #: A run with a verification phase: how long (real time after its ``fitted`` report) the station may
    #: take to send its ``RunVerified``; then its units are filed with a failed ``verification`` check.
    verify_timeout_s: float = Field(default=600.0, gt=0)


#: Final reports remembered, to send again to a station that still retains the run (it missed the report).
_FINALS_KEPT = 4096
#: Verifications kept that came before their run's fit was done (bounded: the oldest are forgotten).
_EARLY_KEPT = 256


@dataclass
class _Filing:
    """A fitted run waiting for the results service's acknowledgements."""

    station: str
    run_id: str
    units: dict[str, UnitReport]
    pending: set[str] = field(default_factory=set)


@dataclass
class _Held:
    """A fitted run with a verification phase, waiting for the station's ``RunVerified``."""

    run: RunReady
    product: Product | None
    #: Each unit's report; those given ``parameters`` to write are the ones verified.
    units: dict[str, UnitReport]
    requests: list[StoreRequest]
    fitted_at: float


def _parameters(record: CalibrationRecord) -> UnitParameters | None:
    """What the station writes into the unit: only for a unit that passed (or is unrated) with all three
    sensors calibrated on every axis."""
    if record.verdict not in (Verdict.PASS, Verdict.UNRATED):
        return None
    sensors: dict[str, SensorParameters] = {}
    for name in ("accel", "mag", "gyro"):
        cal = getattr(record, name)
        if not isinstance(cal, SensorCalibration):
            return None
        try:
            K, b = gain_and_bias(cal)
        except DataError:
            return None
        sensors[name] = SensorParameters(gain=K.tolist(), bias=b.tolist(), output_unit=cal.output_unit)
    return UnitParameters(**sensors)


def _diag(cal: SensorCalibration | FitFailure) -> list[float | None] | None:
    if not isinstance(cal, SensorCalibration):
        return None
    if cal.model.value == "diagonal":
        return list(cal.gain)  # type: ignore[arg-type]
    return [row[i] for i, row in enumerate(cal.gain)]  # type: ignore[index]


class SolverService:
    def __init__(self, session: zenoh.Session, config: SolverConfig, fitter: BatchFitter | None = None) -> None:
        self.config = config
        self.worker = config.worker
        self.keys = LineKeys(config.line)
        self._session = session
        self.fatal = threading.Event()
        self.fatal_reason = ""
        self._fatal_hooks: list[Callable[[], None]] = []
        self._closing = threading.Event()
        # a fitter given is one whose solvers are built already (tests share one across the session)
        self.fitter = fitter if fitter is not None else BatchFitter(config.fit)
        self.default_product = load_product(config.product_file) if config.product_file else None
        t0 = time.monotonic()
        self.fitter.warm(config.warm_poses, 1)
        self.fitter.warm(config.warm_poses, 8)
        log.info("solvers built in %.1f s", time.monotonic() - t0)
        self.delivery = Delivery(session, config.line, config.spool)
        self.counters: dict[str, int] = {
            "runs_fitted": 0, "runs_filed": 0, "runs_failed": 0, "units_fitted": 0, "units_filed": 0,
            "units_rejected": 0, "units_failed": 0, "batches": 0, "batches_split": 0, "runs_fetched": 0,
            "fetches_failed": 0, "reports_repeated": 0, "runs_not_owned": 0,
            "runs_verified": 0, "verifications_timed_out": 0, "verifications_early": 0, "verifications_ignored": 0}
        self.batch_sizes: deque[int] = deque(maxlen=50)  # the latest batches, for the status
        self._lock = threading.RLock()  # filings, final reports, counters: several threads touch them
        self._filing: dict[tuple[str, str], _Filing] = {}
        self._finals: OrderedDict[tuple[str, str], RunReport] = OrderedDict()
        self._held: dict[tuple[str, str], _Held] = {}
        self._early: OrderedDict[tuple[str, str], RunVerified] = OrderedDict()
        #: Runs fetched and handed to the intake (which may not have taken them in yet): not fetched twice.
        self._fetched: OrderedDict[tuple[str, str], None] = OrderedDict()
        self._ready: queue.Queue[RunReady | None] = queue.Queue()
        self._reports = session.declare_publisher(f"{self.keys.base}/solver/reports",
                                                  encoding=zenoh.Encoding(ENCODING_JSON),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self._status = session.declare_queryable(self.keys.solver_status, self._on_status)
        self._worker = threading.Thread(target=self._batches, name="solver batches", daemon=True)
        self._worker.start()
        self._sweep = threading.Event()
        # the solvers already on the line, before any message is taken: a run is owned by one of them
        self.solvers = LiveSolvers(config.worker)
        for reply in session.liveliness().get(self.keys.solvers_alive, timeout=5.0):
            if reply.ok is not None and (wid := solver_of(str(reply.ok.key_expr))) is not None:
                if wid == config.worker:  # the same runs would be fitted twice (the store's dedup saves them)
                    log.warning("another solver with worker id %s is on line %s (or its token has not expired "
                                "yet after a crash); give each solver of a line its own `worker`", wid, config.line)
                self.solvers.joined(wid)
        self._solver_sub = session.liveliness().declare_subscriber(self.keys.solvers_alive, self._on_solver,
                                                                    history=True)
        self.intake = StationIntake(session, config.line, self._on_outcome, config.grace_s, accept=self.owns,
                                    on_fatal=self._die, on_station=self._on_station,
                                    on_partial=lambda _st, _rid: self._sweep.set(), on_verified=self._on_verified)
        self._verify_timer = threading.Thread(target=self._verify_timeouts, name="solver verify timeouts",
                                              daemon=True)
        self._verify_timer.start()
        # announced last: a station that sees the token can rely on the subscriptions being there
        self._token = session.liveliness().declare_token(self.keys.solver_alive(config.worker))
        # then the runs the stations kept for a solver (after a restart: the ones this solver did not file)
        self._adopter = threading.Thread(target=self._adopt_loop, name="solver adopt", daemon=True)
        self._sweep.set()
        self._adopter.start()
        log.info("solver %s ready: line %s", config.worker, config.line)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    # -- ownership and failure ------------------------------------------------------------------------
    def owns(self, station: str, run_id: str) -> bool:
        """This solver fits the run: rendezvous hashing over the live solvers names it."""
        return self.solvers.owns(station, run_id)

    def _on_solver(self, sample: zenoh.Sample) -> None:
        """From Zenoh's thread: a solver's token came or went."""
        wid = solver_of(str(sample.key_expr))
        if wid is None or wid == self.worker:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            if self.solvers.left(wid):
                log.warning("solver %s left the line; its runs are taken over (live: %s)", wid,
                            ", ".join(sorted(self.solvers.snapshot())))
                self._sweep.set()  # fetch the runs this solver owns now from the stations
        elif self.solvers.joined(wid):
            log.info("solver %s joined the line; it owns its share of the runs from now on (live: %s)", wid,
                     ", ".join(sorted(self.solvers.snapshot())))

    def on_fatal(self, hook: Callable[[], None]) -> None:
        """Call ``hook`` (from any thread) when the solver cannot go on; at once if it already cannot."""
        with self._lock:
            self._fatal_hooks.append(hook)
            now = self.fatal.is_set()
        if now:
            hook()

    def _die(self, reason: str) -> None:
        with self._lock:
            if self.fatal.is_set() or self._closing.is_set():
                return
            self.fatal_reason = reason
            self.fatal.set()
            hooks = list(self._fatal_hooks)
        log.critical("solver %s cannot go on: %s. It withdraws from the line (its unfiled runs stay retained at "
                     "the stations for another solver or its restart)", self.worker, reason)
        token = getattr(self, "_token", None)
        if token is not None:
            with suppress(zenoh.ZError):
                token.undeclare()  # the other solvers take its runs over now
        for hook in hooks:
            hook()

    def _on_station(self, station: str, alive: bool) -> None:
        if alive:  # a station back on the bus may hold runs nobody filed
            self._sweep.set()

    def _adopt_loop(self) -> None:
        last = 0.0
        while not self._closing.is_set():
            wanted = self._sweep.wait(1.0)
            if self._closing.is_set():
                return
            if self._session.is_closed():
                self._die("its bus session closed")
                return
            if not self._worker.is_alive():
                self._die("the batch thread died")
                return
            if not wanted and time.monotonic() - last < self.config.adopt_interval_s:
                continue
            self._sweep.clear()
            last = time.monotonic()
            try:
                self.adopt()
            except Exception:  # a bad answer must not end the sweeps; the next one tries again
                log.exception("asking the stations for their retained runs failed")

    def adopt(self) -> int:
        """Ask every station for the runs it retains; fetch and fit the ones this solver owns and knows
        nothing of; send again a final report a station missed. Returns the number of runs fetched."""
        listings: list[RetainedRuns] = []
        for reply in self._session.get(self.keys.all_station_runs, timeout=self.config.fetch_timeout_s):
            if reply.ok is None:
                continue
            try:
                listings.append(RetainedRuns.model_validate_json(reply.ok.payload.to_bytes()))
            except ValidationError as exc:
                self.intake.rejected["runs"] += 1
                log.warning("rejected a run listing on %s: %s", reply.ok.key_expr, exc.errors()[0]["msg"])
        fetched = 0
        for listing in listings:
            for run in listing.runs:
                key = (listing.station, run.run_id)
                with self._lock:
                    final = self._finals.get(key)
                    filing = key in self._filing or key in self._held
                if final is not None:
                    self._count("reports_repeated")
                    self._publish(final)
                    continue
                if filing or key in self._fetched or not self.owns(*key):
                    continue
                if self.intake.assembler.knows(*key) and key not in self.intake.partial:
                    continue  # followed here from its start
                messages = self._fetch(*key)
                if messages is None:
                    self._count("fetches_failed")
                    continue
                if self.intake.replay(listing.station, messages):
                    self._fetched[key] = None
                    while len(self._fetched) > _FINALS_KEPT:
                        self._fetched.popitem(last=False)
                    fetched += 1
                    self._count("runs_fetched")
                    log.info("run %s of station %s fetched from the station (%d messages%s)", run.run_id,
                             listing.station, len(messages), "" if run.complete else ", in progress")
        return fetched

    def _fetch(self, station: str, run_id: str) -> list[tuple[str, bytes]] | None:
        """Every message of a retained run in the station's order, or None if the replay is incomplete."""
        got: dict[int, tuple[str, bytes]] = {}
        total: int | None = None
        try:
            for reply in self._session.get(self.keys.station_run(station, run_id), timeout=self.config.fetch_timeout_s,
                                           consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    log.warning("station %s did not replay run %s: %s", station, run_id,
                                reply.err.payload.to_string() if reply.err is not None else "no answer")
                    return None
                att = reply.ok.attachment
                meta = json.loads(att.to_bytes()) if att is not None else {}
                i, n, kind = meta.get("i"), meta.get("n"), meta.get("kind")
                if not (isinstance(i, int) and isinstance(n, int) and 0 <= i < n and kind in ("events", "samples")):
                    self.intake.rejected["replay"] += 1
                    log.warning("station %s replayed run %s with a message out of place (%r); fetched again later",
                                station, run_id, meta)
                    return None
                total = n
                got[i] = (kind, reply.ok.payload.to_bytes())
        except (zenoh.ZError, ValueError) as exc:
            log.warning("fetching run %s from station %s failed: %s", run_id, station, exc)
            return None
        if total is None or len(got) != total:
            log.warning("station %s replayed %d of %s messages of run %s; fetched again later", station, len(got),
                        total, run_id)
            return None
        return [got[i] for i in range(total)]

    def status(self) -> dict[str, object]:
        lat = sorted(self.delivery.latency_s)
        with self._lock:
            waiting = sorted(rid for _, rid in self._filing)
            verifying = sorted(rid for _, rid in self._held)
        return {
            "worker": self.worker,
            "solvers_alive": sorted(self.solvers.snapshot()),
            **self.counters,
            "fatal": self.fatal_reason or None,
            # every reject: malformed messages (per key), runs that could not be fitted, records refused
            "rejects": {"messages": sum(self.intake.rejected.values()), "runs": self.counters["runs_failed"],
                        "units_failed": self.counters["units_failed"],
                        "store": self.delivery.counters["rejected"]},  # refused here or by the results service
            "rejected_messages": dict(self.intake.rejected),
            "intake": dict(self.intake.counters),
            "runs_waiting_for_acks": waiting,
            "runs_verifying": verifying,
            "assembler": dict(self.intake.assembler.counters),
            "runs_in_progress": self.intake.assembler.in_progress(),
            "stations_alive": sorted(self.intake.stations_alive),
            "batch_sizes": list(self.batch_sizes),
            "deliveries": {**self.delivery.counters, "pending": self.delivery.pending},
            "latency_ready_to_ack_s": {"median": lat[len(lat) // 2] if lat else None,
                                       "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None},
        }

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode(), encoding=zenoh.Encoding(ENCODING_JSON))

    def _publish(self, report: RunReport) -> None:
        with suppress(zenoh.ZError):
            self._reports.put(report.model_dump_json().encode())

    def _report(self, report: RunReport) -> None:
        report = report.model_copy(update={"worker": self.worker})
        if report.final:
            with self._lock:
                self._finals[(report.station, report.run_id)] = report
                while len(self._finals) > _FINALS_KEPT:
                    self._finals.popitem(last=False)
        self._publish(report)

    def _failed(self, station: str, run_id: str, reason: str, serials: list[str], aborted: bool = False) -> None:
        self._count("runs_failed")
        log.warning("run %s of station %s not fitted: %s", run_id, station, reason)
        self._report(RunReport(station=station, run_id=run_id, status="failed", reason=reason, serials=serials,
                               aborted=aborted))

    def _on_outcome(self, outcome: Outcome) -> None:
        station, run_id = (outcome.station, outcome.run_id) if isinstance(outcome, RunFailed) else \
            (outcome.started.station, outcome.started.run_id)
        if not self.owns(station, run_id):  # ownership moved while it ran: its new owner fetched it
            self._count("runs_not_owned")
            log.info("run %s of station %s is now another solver's; not fitted here", run_id, station)
            return
        if isinstance(outcome, RunFailed):
            self._failed(outcome.station, outcome.run_id, outcome.reason, outcome.serials, outcome.aborted)
        else:
            self._ready.put(outcome)

    def _batches(self) -> None:
        try:
            self._batch_loop()
        except BaseException as exc:  # without its batch thread the solver fits nothing: stop, loudly
            log.critical("the solver's batch thread died: %r", exc, exc_info=True)
            self._die(f"the batch thread died: {exc!r}")

    def _batch_loop(self) -> None:
        while True:
            first = self._ready.get()
            if first is None:
                return
            batch = [first]
            deadline = time.monotonic() + self.config.batch_window_s
            stop = False
            while sum(len(r.datasets) for r in batch) < self.config.batch_units:
                try:
                    nxt = self._ready.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            self._fit_batch(batch)
            if stop:
                return

    def _product(self, run: RunReady) -> Product | None:
        """The run's product: the one its station named, else the line's default; None: unrated."""
        if run.started.product is None:
            return self.default_product
        try:
            return Product.model_validate(run.started.product)
        except ValidationError as exc:
            raise DataError(f"the product sent by station {run.started.station} is invalid: "
                            f"{describe_validation_error(exc)}") from exc

    def _fit_batch(self, batch: list[RunReady]) -> None:
        """Fit a batch; if that fails, each run alone, so that one bad run fails only itself."""
        try:
            self._fit(batch)
            return
        except Exception:
            log.exception("fitting a batch of %d run(s) failed%s", len(batch),
                          "; fitting each run alone" if len(batch) > 1 else "")
        if len(batch) > 1:
            self._count("batches_split")
            for run in batch:
                self._fit_batch([run])
            return
        run = batch[0]
        self._failed(run.started.station, run.started.run_id, "internal solver error while fitting the run; see "
                     "the solver log", [d.unit_serial for d in run.datasets])

    def _fit(self, batch: list[RunReady]) -> None:
        products: list[Product | None] = []
        good: list[RunReady] = []
        for run in batch:
            try:
                products.append(self._product(run))
                good.append(run)
            except DataError as exc:  # that run only: the others of the batch are fitted
                self._failed(run.started.station, run.started.run_id, str(exc), [d.unit_serial for d in run.datasets])
        batch = good
        if not batch:
            return
        datasets = [d for run in batch for d in run.datasets]
        limits = [p.limits() if p is not None else Limits() for run, p in zip(batch, products, strict=True)
                  for _ in run.datasets]
        t0 = time.monotonic()
        fits = self.fitter.fit(datasets, limits)
        self.batch_sizes.append(len(datasets))
        self._count("batches")
        self._count("units_fitted", len(fits))
        log.info("fitted %d unit(s) from %d run(s) in %.3f s", len(fits), len(batch), time.monotonic() - t0)
        i = 0
        for run, product in zip(batch, products, strict=True):
            mine: list[UnitFit] = fits[i:i + len(run.datasets)]
            i += len(run.datasets)
            self._hand_over(run, mine, product)

    def _hand_over(self, run: RunReady, fits: list[UnitFit], product: Product | None) -> None:
        """Every unit's record to the results service; the run is final once each is acknowledged. A unit
        whose record cannot be made fails alone."""
        key = (run.started.station, run.started.run_id)
        units: dict[str, UnitReport] = {}
        requests: list[StoreRequest] = []
        for fit in fits:
            serial = fit.dataset.unit_serial
            try:
                record = self._record(run, fit, product)
                units[serial] = self._unit_report(record, fit)
                requests.append(StoreRequest(record=record, files=fit.dataset.files()))
            except Exception as exc:  # that unit only
                log.exception("run %s unit %s: making its record failed", run.started.run_id, serial)
                units[serial] = UnitReport(unit_serial=serial, slot=fit.dataset.slot, verdict=Verdict.ERROR,
                                           status="failed", reasons=[f"the solver could not make its record "
                                                                     f"({type(exc).__name__}: {exc}); see its log"])
        self._count("runs_fitted")
        if run.started.routine.get("verify") is not None:
            self._hold(run, product, units, requests)
            return
        self._file(key, run, units, requests)

    def _file(self, key: tuple[str, str], run: RunReady, units: dict[str, UnitReport],
              requests: list[StoreRequest], fitted: bool = True) -> None:
        with self._lock:
            self._filing[key] = _Filing(key[0], key[1], units, {r.record.unit_serial for r in requests})
        if fitted:
            self._report(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(units.values())))
        for req in requests:
            self.delivery.submit(req, run.ready_at, on_ack=self._on_ack)
        self._maybe_final(key)

    # -- the verification phase -----------------------------------------------------------------------
    def _hold(self, run: RunReady, product: Product | None, units: dict[str, UnitReport],
              requests: list[StoreRequest]) -> None:
        """Report the fit with each verifiable unit's parameters, and keep the records until the station's
        ``RunVerified`` (or the timeout)."""
        key = (run.started.station, run.started.run_id)
        for req in requests:
            if (params := _parameters(req.record)) is not None:
                serial = req.record.unit_serial
                units[serial] = units[serial].model_copy(update={"parameters": params})
        held = _Held(run, product, units, requests, time.monotonic())
        given = sum(u.parameters is not None for u in units.values())
        with self._lock:
            self._held[key] = held
            early = self._early.pop(key, None)
        self._report(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(units.values())))
        log.info("run %s of station %s fitted; %d of %d unit(s) given parameters, waiting for the station's "
                 "verification", key[1], key[0], given, len(units))
        if early is not None:
            self._on_verified(key[0], early, True)

    def _on_verified(self, station: str, event: RunVerified, replayed: bool) -> None:
        """From the intake's thread: a station's verification of a run."""
        key = (station, event.run_id)
        with self._lock:
            held = self._held.pop(key, None)
            if held is None:
                if key in self._finals or key in self._filing or not (replayed or self.owns(*key)):
                    self.counters["verifications_ignored"] += 1  # another solver's, or this one filed it
                    return
                self._early[key] = event  # its fit is not done yet (a run fetched again): used at hand-over
                while len(self._early) > _EARLY_KEPT:
                    self._early.popitem(last=False)
                self.counters["verifications_early"] += 1
                return
        self._count("runs_verified")
        self._release(key, held, event)

    def _verify_timeouts(self) -> None:
        period_s = min(1.0, self.config.verify_timeout_s / 4)
        while not self._closing.wait(period_s):
            now = time.monotonic()
            with self._lock:
                late = [k for k, h in self._held.items() if now - h.fitted_at > self.config.verify_timeout_s]
                expired = [(k, self._held.pop(k)) for k in late]
            for key, held in expired:
                self._count("verifications_timed_out")
                log.warning("run %s of station %s: no verification within %g s; its units are filed as not "
                            "verified", key[1], key[0], self.config.verify_timeout_s)
                try:
                    self._release(key, held, None)
                except Exception:  # that run only: the timer goes on for the others
                    log.exception("filing run %s of station %s after its verification timed out failed", key[1],
                                  key[0])

    def _release(self, key: tuple[str, str], held: _Held, event: RunVerified | None) -> None:
        """Add the verification to every verified unit's record, then hand the records over."""
        slots = {s.slot: s for s in event.slots} if event is not None else {}
        limits = held.product.limits().checks if held.product is not None else Limits().checks
        lsb = held.product.writer.output_lsb if held.product is not None and held.product.writer else None
        rates = {s.slot: s.rate_hz for s in held.run.started.slots}
        # what the station would have read: the unit's own output with a writer, else raw counts
        output: Literal["unit", "raw"] = "unit" if lsb is not None else "raw"
        requests: list[StoreRequest] = []
        verify_doc = held.run.started.routine.get("verify")
        expected = len(verify_doc.get("poses_deg", [])) if isinstance(verify_doc, dict) else 0
        for req in held.requests:
            rec = req.record
            slot = self._verified_slot(key[0], rec, held, event, slots, output, expected)
            if slot is None:  # it fails already: nothing was to be written
                requests.append(req)
                continue
            try:
                verification, checks = verify_unit(slot, rec, lsb, rates[rec.slot],
                                                   held.run.started.mounting_deg, self.config.fit.accel_field,
                                                   self.config.fit.mag_field, limits)
            except Exception as exc:  # a verification that cannot be computed is none: that unit fails
                log.exception("run %s unit %s: computing its verification failed", key[1], rec.unit_serial)
                verification = None
                checks = [Window().check("verification", None, detail=(
                    f"the solver could not compute the verification ({type(exc).__name__}: {exc}); see its log"))]
            all_checks = [*rec.checks, *checks]
            record = rec.model_copy(update={
                "verification": verification, "checks": all_checks,
                "verdict": CalibrationRecord.overall([rec.accel, rec.mag, rec.gyro], all_checks,
                                                     rated=held.product is not None)})
            files = dict(req.files)
            if verification is not None and verification.poses:
                files[VERIFICATION_FILE] = verification_csv(verification)
            requests.append(StoreRequest(record=record, files=files))
            unit = held.units[rec.unit_serial]
            failed = [c for c in checks if c.failed]
            held.units[rec.unit_serial] = unit.model_copy(update={
                "verdict": record.verdict, "failed_checks": record.failed_checks(),
                "reasons": unit.reasons + [f"verification: {c.name}: {c.detail}" for c in failed
                                           if c.name == "verification"]})
        self._file(key, held.run, held.units, requests, fitted=False)

    def _verified_slot(self, station: str, rec: CalibrationRecord, held: _Held, event: RunVerified | None,
                       slots: dict[int, SlotVerification], output: Literal["unit", "raw"],
                       expected: int) -> SlotVerification | None:
        """What the station's verification says of the unit, or why it says nothing that counts (then its
        checks fail); None for a unit that was not to be written (it fails already)."""
        def unverified(reason: str) -> SlotVerification:
            return SlotVerification(slot=rec.slot, unit_serial=rec.unit_serial, output=output, reason=reason)

        if held.units[rec.unit_serial].parameters is None:
            if rec.verdict in (Verdict.PASS, Verdict.UNRATED):  # good numbers that could not be written
                return unverified("its calibration has an axis without a gain or bias, so no parameters could be "
                                  "written into the unit: it was not verified")
            return None
        if event is None:
            return unverified(f"no verification from station {station} within {self.config.verify_timeout_s:g} s; "
                              "the unit was not verified: test it again")
        slot = slots.get(rec.slot)
        if slot is None or slot.unit_serial != rec.unit_serial:
            found = (f"no slot {rec.slot}" if slot is None else
                     f"unit {slot.unit_serial!r} in slot {rec.slot}, not {rec.unit_serial!r}")
            why = f" ({event.reason})" if event.reason else ""
            return unverified(f"station {station}'s verification has {found}{why}; the unit was not verified: "
                              "test it again")
        if slot.skipped:  # the station was told to verify it: not doing so is no verification
            return slot.model_copy(update={"skipped": False, "reason": slot.reason or "the station skipped it"})
        if not slot.reason and (event.reason or len(slot.poses) < expected):
            # cut short (an abort, a device): what was measured is checked, but it is no whole verification
            return slot.model_copy(update={"reason": event.reason or (
                f"{len(slot.poses)} of the routine's {expected} verification poses measured")})
        return slot

    def _unit_report(self, record: CalibrationRecord, fit: UnitFit) -> UnitReport:
        return UnitReport(
            unit_serial=record.unit_serial, slot=record.slot, verdict=record.verdict,
            accel_gain=_diag(fit.accel), gyro_gain=_diag(fit.gyro), mag_gain=_diag(fit.mag),
            accel_rms=fit.accel.quality.rms if isinstance(fit.accel, SensorCalibration) else None,
            mag_rms=fit.mag.quality.rms if isinstance(fit.mag, SensorCalibration) else None,
            reasons=[f"{r.sensor.value}: {r.reason}" for r in (fit.accel, fit.mag, fit.gyro)
                     if isinstance(r, FitFailure)],
            failed_checks=record.failed_checks(),
        )

    def _on_ack(self, req: StoreRequest, ack: StoreAck) -> None:
        """From a delivery thread: the results service's word on one unit."""
        rec = req.record
        key = (rec.station, rec.run_id)
        with self._lock:
            filing = self._filing.get(key)
            if filing is None or rec.unit_serial not in filing.pending:
                return
            unit = filing.units[rec.unit_serial]
            rejected = ack.status == "rejected"
            filing.units[rec.unit_serial] = unit.model_copy(update={
                "status": "rejected" if rejected else "filed", "ack": ack.status,
                "reasons": unit.reasons + ([f"the results service rejected the record: {ack.reason}"] if rejected
                                           else [])})
            filing.pending.discard(rec.unit_serial)
        self._maybe_final(key)

    def _maybe_final(self, key: tuple[str, str]) -> None:
        with self._lock:
            filing = self._filing.get(key)
            if filing is None or filing.pending:
                return
            del self._filing[key]
            units = list(filing.units.values())
            for u in units:
                self.counters["units_filed" if u.status == "filed" else
                              "units_rejected" if u.status == "rejected" else "units_failed"] += 1
        bad = [u for u in units if u.status != "filed"]
        if bad:
            self._count("runs_failed")
            reason = "; ".join(f"unit {u.unit_serial} {u.status}: {'; '.join(u.reasons)}" for u in bad)
            log.warning("run %s of station %s: %d of %d unit(s) not filed: %s", key[1], key[0], len(bad), len(units),
                        reason)
            self._report(RunReport(station=key[0], run_id=key[1], status="failed", reason=reason, units=units))
        else:
            self._count("runs_filed")
            log.info("run %s of station %s filed: %d unit(s)", key[1], key[0], len(units))
            self._report(RunReport(station=key[0], run_id=key[1], status="filed", units=units))

    def _record(self, run: RunReady, fit: UnitFit, product: Product | None) -> CalibrationRecord:
        s = run.started
        results = [fit.accel, fit.mag, fit.gyro]
        return CalibrationRecord(
            unit_serial=fit.dataset.unit_serial, station=s.station, line=s.line, run_id=s.run_id,
            slot=fit.dataset.slot, started_at=s.started_at, ended_at=run.completed.ended_at,
            routine_name=s.routine_name, routine_hash=s.routine_hash, software_version=s.software_version,
            solver_version=__version__, accel=fit.accel, mag=fit.mag, gyro=fit.gyro,
            product_name=product.name if product else None, product_hash=product.digest() if product else None,
            checks=fit.checks, verdict=CalibrationRecord.overall(results, fit.checks, rated=product is not None),
            site=self.config.fit.site.values() if self.config.fit.site is not None else None,
        )

    def close(self) -> None:
        self._closing.set()
        self._sweep.set()
        self._adopter.join(timeout=self.config.fetch_timeout_s + 5)
        self._verify_timer.join(timeout=5)
        self.intake.close()
        self._ready.put(None)
        self._worker.join(timeout=30)
        self.delivery.close()
        for e in (self._reports, self._status, self._token, self._solver_sub):
            with suppress(zenoh.ZError):
                e.undeclare()
