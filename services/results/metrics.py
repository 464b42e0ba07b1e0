"""The results service's Prometheus metrics, in a registry of its own: units filed by verdict, how long a record
takes to store (validated, written, fsynced, indexed), the store requests by outcome, its queues, the results
disk, and the hand-off to the MES."""

from __future__ import annotations

import shutil
import threading
from collections import Counter as Counts
from collections.abc import Iterable
from typing import Protocol

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.metrics_core import Metric

from services.metrics.families import Kind, Snapshot, counter, gauge
from services.results.mes_push import MesPusher
from services.results.store import ResultStore


class Results(Protocol):
    """What the metrics read of the results service (which holds them: no import of it here)."""

    counters: Counts[str]
    store: ResultStore
    failed: threading.Event
    mes: MesPusher | None

    def requests_waiting(self) -> int: ...

    def lookups_waiting(self) -> int: ...

EXPORTED: dict[str, Kind] = {
    "linecal_results_units_filed": "counter",
    "linecal_results_store_requests": "counter",
    "linecal_results_store_seconds": "histogram",
    "linecal_results_plots": "counter",
    "linecal_results_queue": "gauge",
    "linecal_results_disk_free_bytes": "gauge",
    "linecal_results_disk_used_ratio": "gauge",
    "linecal_results_failed": "gauge",
    "linecal_results_mes_pushes": "counter",
    "linecal_results_mes_outbox_records": "gauge",
    "linecal_results_mes_dead_letters": "gauge",
}

#: A record with its datasets takes tens of milliseconds to store on a disk that keeps up; seconds mean a
#: disk in trouble.
STORE_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
#: Store request outcomes always shown (0 until they happen, so a dashboard's rate has a series).
OUTCOMES = ("stored", "duplicates", "rejected", "busy", "write_errors", "errors")


class ResultsMetrics:
    def __init__(self, service: Results) -> None:
        self._service = service
        self.registry = CollectorRegistry()
        self.store_seconds = Histogram("linecal_results_store_seconds", "Seconds to store one record and its "
                                       "datasets (written, fsynced, indexed)", buckets=STORE_BUCKETS_S,
                                       registry=self.registry)
        self.filed = Counter("linecal_results_units_filed", "Units filed (a new record stored), by verdict",
                             ["verdict"], registry=self.registry)
        self.registry.register(Snapshot(self._families))

    def _families(self) -> Iterable[Metric]:
        s = self._service
        counts = dict(s.counters)
        yield counter("linecal_results_store_requests", "Store requests by outcome: stored, duplicates (that unit "
                      "and run stored before), rejected (invalid), busy (queue full, retried), write_errors (the "
                      "disk), errors", {k: counts.get(k, 0) for k in OUTCOMES}, "outcome")
        yield counter("linecal_results_plots", "Plots: units plotted, plot errors, and waits for disk space",
                      {"units_plotted": counts.get("units_plotted", 0), "errors": counts.get("plot_errors", 0),
                       "waiting_space": counts.get("plots_waiting_space", 0)}, "outcome")
        yield gauge("linecal_results_queue", "Requests waiting: store requests and look-ups",
                    {"store": s.requests_waiting(), "lookups": s.lookups_waiting()}, "queue")
        try:
            disk = shutil.disk_usage(s.store.out)
        except OSError:
            pass  # the directory is gone: the readiness says so
        else:
            yield gauge("linecal_results_disk_free_bytes", "Bytes free on the results directory's disk", disk.free)
            yield gauge("linecal_results_disk_used_ratio", "Share of the results directory's disk in use",
                        disk.used / disk.total if disk.total else 0.0)
        yield gauge("linecal_results_failed", "1 once the results service cannot go on (it exits to be restarted)",
                    1.0 if s.failed.is_set() else 0.0)
        mes = s.mes
        if mes is not None:
            yield counter("linecal_results_mes_pushes", "Pushes to the MES: accepted, retried (no answer or a "
                          "temporary refusal), dead_lettered (refused for good), queue_errors (not queued)",
                          {k: mes.counters.get(k, 0) for k in ("accepted", "retried", "dead_lettered", "queue_errors")},
                          "outcome")
            yield gauge("linecal_results_mes_outbox_records", "Filed records waiting to be pushed to the MES",
                        mes.waiting())
            yield gauge("linecal_results_mes_dead_letters", "Records in the MES dead-letter folder",
                        len(mes.outbox.dead_letters()))
