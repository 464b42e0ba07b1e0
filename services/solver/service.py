"""The solver service. Follows every station, batches fits across stations, hands each unit's record to
the results service, and reports every run's outcome on the bus: ``fitted`` when the records are handed
over, then the final word, ``filed`` once the results service acknowledged every unit, or ``failed``.

Several solvers may share a line, each with its own ``worker`` id: each run is fitted by the live solver
that rendezvous hashing names (``services.solver.ownership``); when a solver's token goes, the survivors
fetch the runs it owned from the stations.

Nothing is lost to a solver crash: a station keeps each run's messages until its final report, and a solver
that starts fetches the retained runs it owns and fits them (``services.solver.adoption``). A record handed
over twice (a run fetched again after a restart) is stored once: the delivery sends a waiting record once,
and the results store acknowledges a second request for the same unit and run as ``duplicate``. An error
the solver cannot recover from (its intake or batch thread died, its bus session closed) sets ``fatal``:
``linecal solver`` then exits non-zero, so that the service manager restarts it, instead of hanging with its
token alive.

A run whose routine ends with a verification phase is held after its fit until the station's verification
(``services.solver.verification_hold``). Where each run is in its life (held, filing, final) is the run
ledger's (``services.solver.ledger``); the service composes the parts: intake, batching, the hold, delivery,
adoption, and the reports on the bus.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from contextlib import suppress

import zenoh

from services.metrics.endpoint import MetricsEndpoint
from services.metrics.health import bus_problems
from services.solver.adoption import Adopter
from services.solver.assembler import Outcome, RunFailed, RunReady
from services.solver.batching import Batcher
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.delivery import Delivery
from services.solver.fitting import BatchFitter, UnitFit
from services.solver.intake import StationIntake
from services.solver.ledger import RunKey, RunLedger
from services.solver.metrics import SolverMetrics
from services.solver.ownership import LiveSolvers
from services.solver.presence import StationPresence
from services.solver.records import make_record, station_seconds, store_requests, unit_report
from services.solver.run_datasets import static_pose_count
from services.solver.verification_hold import VerificationHold
from shared.bus import router_events
from shared.logtext import LOGGED_REASON, printable
from shared.product import Product, load_product
from shared.records import CalibrationRecord, Verdict
from shared.signing import load_signer
from shared.wire.keys import LineKeys, solver_of
from shared.wire.messages import ENCODING_JSON
from shared.wire.results import RunReport, StoreAck, StoreRequest, UnitReport

__all__ = ["SolverConfig", "SolverService"]

log = logging.getLogger("linecal.solver")


class SolverService:
    def __init__(self, session: zenoh.Session, config: SolverConfig, fitter: BatchFitter | None = None) -> None:
        self.config = config
        self.worker = config.worker
        self.keys = LineKeys(config.line)
        self._session = session
        self.fatal = threading.Event()
        self.fatal_reason = ""
        self._fatal_hooks: list[Callable[[], None]] = []
        self._fatal_lock = threading.Lock()
        self._closing = threading.Event()
        # a fitter given is one whose solvers are built already (tests share one across the session)
        self.fitter = fitter if fitter is not None else BatchFitter(config.fit)
        default_product = load_product(config.product_file) if config.product_file else None
        # read once, before anything is fitted: a key that cannot be used stops the solver at start, not at filing
        self.signer = load_signer(config.signing_key_file) if config.signing_key_file is not None else None
        if self.signer is None:
            log.warning("solver %s has no signing_key_file: its records are filed unsigned (\"signature\": null) "
                        "and `linecal results verify` fails them unless given --allow-unsigned", config.worker)
        else:
            log.info("records are signed with key %s", self.signer.key_id)
        t0 = time.monotonic()
        self.fitter.warm(config.warm_poses, config.batch_units)
        log.info("solvers built in %.1f s", time.monotonic() - t0)
        self.delivery = Delivery(session, config.line, config.spool)
        self.counters = Counters()
        self.ledger = RunLedger()
        self.metrics = SolverMetrics(self)  # read at each scrape: the endpoint opens once the parts are made
        self._reports = session.declare_publisher(f"{self.keys.base}/solver/reports",
                                                  encoding=zenoh.Encoding(ENCODING_JSON),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self._status = session.declare_queryable(self.keys.solver_status, self._on_status)
        self.batcher = Batcher(config, self.fitter, default_product, self.counters, self._hand_over,
                               self._failed, self._die, on_fitted=self.metrics.batch_fit.observe)
        self._ready = self.batcher.ready
        self.presence = StationPresence()
        self.hold = VerificationHold(config, self.ledger, self.counters, self._announce, self._file, self.owns,
                                     self.presence)
        self.adopter = Adopter(session, config, self.ledger, self.counters, self.owns, self._publish,
                               self._why_not_alive, self._die, self.hold)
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
        self.intake = StationIntake(session, config, self._on_outcome, accept=self.owns,
                                    on_fatal=self._die, on_station=self._on_station,
                                    on_partial=lambda _st, _rid: self.adopter.request_sweep(),
                                    on_verified=self.hold.on_verified, on_aborted=self.hold.on_aborted,
                                    presence=self.presence,
                                    on_repair=self.adopter.repair,
                                    on_started=lambda started: self.batcher.prepare(static_pose_count(started)))
        # while the solver has no router, the stations it cannot see are not gone
        self._router = router_events(session, lambda up, _router: self.intake.bus(up))
        # announced last: a station that sees the token can rely on the subscriptions being there
        self._token = session.liveliness().declare_token(self.keys.solver_alive(config.worker))
        # then the runs the stations kept for a solver (after a restart: the ones this solver did not file)
        self.adopter.start(self.intake)
        self.endpoint: MetricsEndpoint | None = None
        if config.metrics.enabled:
            try:
                self.endpoint = MetricsEndpoint(config.metrics, self.metrics.registry, lambda: self.fatal_reason,
                                                self._not_ready, "solver")
            except BaseException:
                self.close()  # its port is taken: nothing of it stays on the line
                raise
        log.info("solver %s ready: line %s", config.worker, config.line)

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
                self.adopter.request_sweep()  # fetch the runs this solver owns now from the stations
        elif self.solvers.joined(wid):
            log.info("solver %s joined the line; it owns its share of the runs from now on (live: %s)", wid,
                     ", ".join(sorted(self.solvers.snapshot())))

    def on_fatal(self, hook: Callable[[], None]) -> None:
        """Call ``hook`` (from any thread) when the solver cannot go on; at once if it already cannot."""
        with self._fatal_lock:
            self._fatal_hooks.append(hook)
            now = self.fatal.is_set()
        if now:
            hook()

    def _not_ready(self) -> list[str]:
        """What keeps the solver from fitting and filing now (its ``/readyz``)."""
        return ([f"it cannot go on: {self.fatal_reason}"] if self.fatal_reason else []) + bus_problems(self._session)

    def _why_not_alive(self) -> str:
        if self._session.is_closed():
            return "its bus session closed"
        if not self.batcher.thread.is_alive():
            return "the batch thread died"
        return ""

    def _die(self, reason: str) -> None:
        with self._fatal_lock:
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
            self.adopter.request_sweep()

    def adopt(self) -> int:
        """Ask the stations for their retained runs now (``services.solver.adoption``); the runs fetched."""
        return self.adopter.adopt()

    # -- status and reports ---------------------------------------------------------------------------
    def status(self) -> dict[str, object]:
        lat = sorted(self.delivery.latency_s)
        counters = self.counters.snapshot()
        return {
            "worker": self.worker,
            "solvers_alive": sorted(self.solvers.snapshot()),
            **counters,
            "fatal": self.fatal_reason or None,
            # every reject: malformed messages (per key), runs that could not be fitted, records refused
            "rejects": {"messages": sum(self.intake.rejected.values()), "runs": counters["runs_failed"],
                        "units_failed": counters["units_failed"],
                        "store": self.delivery.counters["rejected"]},  # refused here or by the results service
            "rejected_messages": dict(self.intake.rejected),
            "runs_failed_latest": self.counters.failures(),  # with their reasons
            "intake": dict(self.intake.counters),
            "runs_waiting_for_acks": self.ledger.filing_runs(),
            "runs_verifying": self.ledger.held_runs(),
            "assembler": dict(self.intake.assembler.counters),
            "runs_in_progress": self.intake.assembler.in_progress(),
            "stations_alive": self.presence.alive(),
            "batch_sizes": list(self.batcher.batch_sizes),
            "deliveries": {**self.delivery.counters, "pending": self.delivery.pending},
            "latency_ready_to_ack_s": {"median": lat[len(lat) // 2] if lat else None,
                                       "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None},
        }

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode(), encoding=zenoh.Encoding(ENCODING_JSON))

    def _publish(self, report: RunReport) -> None:
        with suppress(zenoh.ZError):
            self._reports.put(report.model_dump_json().encode())

    def _announce(self, report: RunReport) -> None:
        """The run report on the bus, signed by this solver; a final one the ledger keeps to send again."""
        report = report.model_copy(update={"worker": self.worker})
        if report.final:
            self.ledger.final(report)
        self._publish(report)

    def _failed(self, station: str, run_id: str, reason: str, serials: list[str], aborted: bool = False) -> None:
        self.counters.count("runs_failed")
        self.counters.failed(station, run_id, reason)
        log.warning("run %s of station %s not fitted: %s", printable(run_id), printable(station),
                    printable(reason, LOGGED_REASON))
        self._announce(RunReport(station=station, run_id=run_id, status="failed", reason=reason, serials=serials,
                               aborted=aborted))

    # -- a run's way: assembled, fitted, (held,) filed --------------------------------------------------
    def _on_outcome(self, outcome: Outcome) -> None:
        station, run_id = (outcome.station, outcome.run_id) if isinstance(outcome, RunFailed) else \
            (outcome.started.station, outcome.started.run_id)
        if not self.owns(station, run_id):  # ownership moved while it ran: its new owner fetched it
            self.counters.count("runs_not_owned")
            log.info("run %s of station %s is now another solver's; not fitted here", run_id, station)
            return
        if isinstance(outcome, RunFailed):
            self._failed(outcome.station, outcome.run_id, outcome.reason, outcome.serials, outcome.aborted)
        else:
            self._ready.put(outcome)

    def _record(self, run: RunReady, fit: UnitFit, product: Product | None) -> CalibrationRecord:
        site = self.config.fit.site.values() if self.config.fit.site is not None else None
        return make_record(run, fit, product, site)

    def _hand_over(self, run: RunReady, fits: list[UnitFit], product: Product | None) -> Callable[[], None]:
        """The run's fit to its station now; what returns files its records (each unit's dataset files, the
        slow part), once every run of the batch has heard its fit. A unit whose record cannot be made fails
        alone; the run is final once each is acknowledged."""
        key = (run.started.station, run.started.run_id)
        units: dict[str, UnitReport] = {}
        made: list[tuple[CalibrationRecord, UnitFit]] = []
        for fit in fits:
            serial = fit.dataset.unit_serial
            try:
                record = self._record(run, fit, product)
                units[serial] = unit_report(record, fit)
                made.append((record, fit))
            except Exception as exc:  # that unit only
                log.exception("run %s unit %s: making its record failed", run.started.run_id, serial)
                units[serial] = UnitReport(unit_serial=serial, slot=fit.dataset.slot, verdict=Verdict.ERROR,
                                           status="failed", reasons=[f"the solver could not make its record "
                                                                     f"({type(exc).__name__}: {exc}); see its log"])
        self.counters.count("runs_fitted")
        self._observe(run, units)
        records, datasets = [record for record, _ in made], [fit.dataset for _, fit in made]
        if run.started.routine.get("verify") is not None:
            attach = self.hold.hold(run, product, units, records)
            return lambda: attach(store_requests(records, datasets))
        self._announce(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(units.values())))
        return lambda: self._file(key, run, units, store_requests(records, datasets), False)

    def _observe(self, run: RunReady, units: dict[str, UnitReport]) -> None:
        """The run's fit latency, its cycle on its station's clock and its units' verdicts, for the metrics."""
        self.metrics.fit_latency.observe(max(0.0, time.monotonic() - run.ready_at))
        cycle_s = station_seconds(run.started.t_s, run.completed.t_s)
        if cycle_s is not None:
            self.metrics.cycle.observe(cycle_s)
        for unit in units.values():
            self.metrics.verdicts.labels(unit.verdict.value).inc()

    def _file(self, key: RunKey, run: RunReady, units: dict[str, UnitReport], requests: list[StoreRequest],
              fitted: bool) -> None:
        if self.signer is not None:  # the one way out to the results service: every record is signed here, last
            requests = [r.model_copy(update={"record": self.signer.sign(r.record)}) for r in requests]
        self.ledger.file(key, units, {r.record.unit_serial for r in requests})
        if fitted:
            self._announce(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(units.values())))
        for req in requests:
            self.delivery.submit(req, run.ready_at, on_ack=self._on_ack)
        self._maybe_final(key)

    def _on_ack(self, req: StoreRequest, ack: StoreAck) -> None:
        """From a delivery thread: the results service's word on one unit."""
        rec = req.record
        rejected = ack.status == "rejected"

        def acked(unit: UnitReport) -> UnitReport:
            return unit.model_copy(update={
                "status": "rejected" if rejected else "filed", "ack": ack.status,
                "reasons": unit.reasons + ([f"the results service rejected the record: {ack.reason}"] if rejected
                                           else [])})

        if self.ledger.ack((rec.station, rec.run_id), rec.unit_serial, acked):
            self._maybe_final((rec.station, rec.run_id))

    def _maybe_final(self, key: RunKey) -> None:
        units = self.ledger.finish(key)
        if units is None:
            return
        for u in units:
            self.counters.count("units_filed" if u.status == "filed" else
                                "units_rejected" if u.status == "rejected" else "units_failed")
        bad = [u for u in units if u.status != "filed"]
        if bad:
            self.counters.count("runs_failed")
            reason = "; ".join(f"unit {u.unit_serial} {u.status}: {'; '.join(u.reasons)}" for u in bad)
            self.counters.failed(key[0], key[1], reason)
            log.warning("run %s of station %s: %d of %d unit(s) not filed: %s", key[1], key[0], len(bad), len(units),
                        printable(reason, LOGGED_REASON))
            self._announce(RunReport(station=key[0], run_id=key[1], status="failed", reason=reason, units=units))
        else:
            self.counters.count("runs_filed")
            log.info("run %s of station %s filed: %d unit(s)", key[1], key[0], len(units))
            self._announce(RunReport(station=key[0], run_id=key[1], status="filed", units=units))

    def close(self) -> None:
        self._closing.set()
        if self.endpoint is not None:
            self.endpoint.close()
        self.adopter.close()
        self.hold.close()
        self.intake.close()
        self.batcher.close()
        self.delivery.close()
        for e in (self._reports, self._status, self._token, self._solver_sub, self._router):
            with suppress(zenoh.ZError):
                e.undeclare()
