"""The solver's Prometheus metrics, in a registry of its own (several solvers may share a process: the demo, the
tests): the counters its status keeps, read at each scrape, and the histograms of what takes time.

Histograms, observed as runs go: the fit latency (a run's last message in to its fit handed to its station,
what the station waits for, gimbal still), a batch's fit, and the run's cycle on its station's clock."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Sized
from typing import Protocol

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.metrics_core import Metric

from services.metrics.families import Kind, Snapshot, counter, gauge
from services.solver.batching import Batcher
from services.solver.counters import Counters
from services.solver.delivery import Delivery
from services.solver.intake import StationIntake
from services.solver.ledger import RunLedger
from services.solver.ownership import LiveSolvers
from services.solver.presence import StationPresence


class Solver(Protocol):
    """What the metrics read of the solver service (which holds them: no import of it here)."""

    worker: str
    counters: Counters
    intake: StationIntake
    delivery: Delivery
    batcher: Batcher
    ledger: RunLedger
    presence: StationPresence
    solvers: LiveSolvers
    fatal: threading.Event

#: Every metric the solver exports, by name (without ``_total``) and kind.
EXPORTED: dict[str, Kind] = {
    "linecal_solver_runs": "counter",
    "linecal_solver_units": "counter",
    "linecal_solver_units_fitted_by_verdict": "counter",
    "linecal_solver_batches": "counter",
    "linecal_solver_blocks": "counter",
    "linecal_solver_repairs": "counter",
    "linecal_solver_runs_fetched": "counter",
    "linecal_solver_messages_rejected": "counter",
    "linecal_solver_store_requests": "counter",
    "linecal_solver_queue_runs": "gauge",
    "linecal_solver_records_pending": "gauge",
    "linecal_solver_stations_alive": "gauge",
    "linecal_solver_solvers_alive": "gauge",
    "linecal_solver_fatal": "gauge",
    "linecal_solver_fit_latency_seconds": "histogram",
    "linecal_solver_batch_fit_seconds": "histogram",
    "linecal_solver_cycle_seconds": "histogram",
}

#: Seconds from a run's last message to its fit: a warm batch fits in well under a second, a cold build
#: (a new routine shape) takes tens of seconds.
FIT_BUCKETS_S = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0)
#: A run's length on its station's clock: the shipped routines take 23 s to about 2.5 min.
CYCLE_BUCKETS_S = (15.0, 20.0, 25.0, 30.0, 45.0, 60.0, 90.0, 120.0, 180.0, 300.0, 600.0)


class SolverMetrics:
    def __init__(self, service: Solver) -> None:
        self._service = service
        self.registry = CollectorRegistry()
        self.fit_latency = Histogram("linecal_solver_fit_latency_seconds",
                                     "Seconds from a run's last message to its fit handed to its station",
                                     buckets=FIT_BUCKETS_S, registry=self.registry)
        self.batch_fit = Histogram("linecal_solver_batch_fit_seconds", "Seconds one batch of units took to fit",
                                   buckets=FIT_BUCKETS_S, registry=self.registry)
        self.cycle = Histogram("linecal_solver_cycle_seconds",
                               "A fitted run's length on its station's clock (first move to its last segment)",
                               buckets=CYCLE_BUCKETS_S, registry=self.registry)
        self.verdicts = Counter("linecal_solver_units_fitted_by_verdict", "Units fitted, by the verdict of their "
                                "record (PASS, FAIL, ERROR, UNRATED)", ["verdict"], registry=self.registry)
        self.registry.register(Snapshot(self._families))

    def _families(self) -> Iterable[Metric]:
        s = self._service
        c = s.counters.snapshot()
        assembler = dict(s.intake.assembler.counters)
        deliveries = dict(s.delivery.counters)
        yield counter("linecal_solver_runs", "Runs by outcome: fitted (every run fitted), then filed or failed "
                      "(final: failed includes runs never fitted and runs a unit of which was not filed)",
                      {"fitted": c["runs_fitted"], "filed": c["runs_filed"], "failed": c["runs_failed"],
                       "verified": c["runs_verified"]}, "outcome")
        yield counter("linecal_solver_units", "Units by outcome: fitted, then filed, rejected by the results "
                      "service, or failed", {"fitted": c["units_fitted"], "filed": c["units_filed"],
                                             "rejected": c["units_rejected"], "failed": c["units_failed"]}, "outcome")
        yield counter("linecal_solver_batches", "Batches fitted", c["batches"])
        yield counter("linecal_solver_blocks", "Sample blocks: received, duplicate (sent twice), late (after their "
                      "run ended) and dropped (of runs whose start never came, past unstarted_max_bytes)",
                      {"received": assembler.get("blocks", 0), "duplicate": assembler.get("duplicate_blocks", 0),
                       "late": assembler.get("late_blocks", 0),
                       "dropped": assembler.get("unstarted_blocks_dropped", 0)}, "kind")
        yield counter("linecal_solver_repairs", "Asks to a station's retention for the blocks and segments a run "
                      "lacked (refetched), by whether the station answered",
                      {"answered": c["repairs_answered"], "unanswered": c["repairs_unanswered"]}, "outcome")
        yield counter("linecal_solver_runs_fetched", "Runs fetched whole from the stations' retention (after a "
                      "solver restart or a solver left)", c["runs_fetched"])
        yield counter("linecal_solver_messages_rejected", "Malformed messages dropped", sum(s.intake.rejected.values()))
        yield counter("linecal_solver_store_requests", "Records sent to the results service, by what came of them",
                      {k: deliveries.get(k, 0) for k in ("sent", "acked", "retries", "rejected", "resubmitted")},
                      "outcome")
        yield gauge("linecal_solver_queue_runs", "Runs waiting at each stage: assembling (messages coming in), "
                    "ready (waiting for a batch), verifying (fitted, held for the station's verification) and "
                    "filing (records waiting for the results service's acknowledgement)",
                    {"assembling": _count(s.intake.assembler.in_progress), "ready": s.batcher.ready.qsize(),
                     "verifying": len(s.ledger.held_runs()), "filing": len(s.ledger.filing_runs())}, "stage")
        yield gauge("linecal_solver_records_pending", "Records not yet acknowledged by the results service (in "
                    "the spool when it has one)", s.delivery.pending)
        yield gauge("linecal_solver_stations_alive", "Stations whose liveliness token the solver sees",
                    len(s.presence.alive()))
        yield gauge("linecal_solver_solvers_alive", "Solvers of the line this one sees, itself included",
                    len(s.solvers.snapshot()))
        yield gauge("linecal_solver_fatal", "1 once the solver cannot go on (it exits to be restarted)",
                    1.0 if s.fatal.is_set() else 0.0)


def _count(items: Callable[[], Sized]) -> int:
    """The length of what ``items`` returns, 0 if another thread changed it as it was read (a scrape is not
    worth a lock on the intake)."""
    try:
        return len(items())
    except RuntimeError:
        return 0
