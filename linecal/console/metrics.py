"""The console's Prometheus metrics: each station as the console sees it on the bus (on the line, degraded,
its run's progress, the counters its state carries: device reopens, retention use), so no station PC opens a
port; and the line's services as the console sees them. A registry of its own, read at each scrape from the
line view."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.metrics_core import Metric

from linecal.console.live import LineView
from services.metrics.families import Kind, Snapshot, counter, gauge

EXPORTED: dict[str, Kind] = {
    "linecal_station_up": "gauge",
    "linecal_station_degraded": "gauge",
    "linecal_station_run_progress": "gauge",
    "linecal_station_device_reopens": "counter",
    "linecal_station_retention_runs": "gauge",
    "linecal_station_retention_bytes": "gauge",
    "linecal_station_retention_dropped": "counter",
    "linecal_console_stations": "gauge",
    "linecal_console_solvers_alive": "gauge",
    "linecal_console_results_alive": "gauge",
    "linecal_console_messages_dropped": "counter",
}
#: Run statuses the console shows (``StationView.run_status``): each always has a series.
RUN_STATUSES = ("idle", "starting", "running", "fitting", "filing", "done", "failed", "aborted")


def console_registry(view: LineView) -> CollectorRegistry:
    registry = CollectorRegistry()
    registry.register(Snapshot(lambda: _families(view)))
    return registry


def _families(view: LineView) -> Iterable[Metric]:
    snap = view.snapshot()
    stations: list[dict[str, Any]] = snap["stations"]
    up = GaugeMetricFamily("linecal_station_up", "1 while the station's liveliness token is on the bus",
                           labels=["station"])
    degraded = GaugeMetricFamily("linecal_station_degraded", "1 while a device of the station is down and being "
                                 "reopened", labels=["station"])
    progress = GaugeMetricFamily("linecal_station_run_progress", "The station's run, done share (0 when idle)",
                                 labels=["station"])
    reopens = CounterMetricFamily("linecal_station_device_reopens", "Devices of the station opened again after "
                                  "they failed, by whether the attempt worked", labels=["station", "outcome"])
    runs = GaugeMetricFamily("linecal_station_retention_runs", "Runs the station retains until their final report",
                             labels=["station"])
    size = GaugeMetricFamily("linecal_station_retention_bytes", "Bytes of the runs the station retains",
                             labels=["station"])
    dropped = CounterMetricFamily("linecal_station_retention_dropped", "Runs the station's retention bounds "
                                  "dropped before their final report", labels=["station"])
    by_status = dict.fromkeys(RUN_STATUSES, 0)
    for st in stations:
        sid = st["station"]
        state = st["state"] or {}
        by_status[st["run_status"]] = by_status.get(st["run_status"], 0) + 1
        up.add_metric([sid], 1.0 if st["alive"] else 0.0)
        degraded.add_metric([sid], 1.0 if state.get("health") == "degraded" else 0.0)
        progress.add_metric([sid], float(state.get("progress", 0.0)) if state.get("run_id") else 0.0)
        counts = state.get("counts")
        if counts:  # a station that sends its counters (not before its first state)
            reopens.add_metric([sid, "ok"], counts["reopens"])
            reopens.add_metric([sid, "failed"], counts["reopens_failed"])
            runs.add_metric([sid], counts["retention_runs"])
            size.add_metric([sid], counts["retention_bytes"])
            dropped.add_metric([sid], counts["retention_dropped"])
    yield from (up, degraded, progress, reopens, runs, size, dropped)
    yield gauge("linecal_console_stations", "Stations by their run's status as the console shows it", by_status,
                "status")
    yield gauge("linecal_console_solvers_alive", "Solvers the console sees on the line", len(snap["solver"]["workers"]))
    yield gauge("linecal_console_results_alive", "1 while the results service's token is on the bus",
                1.0 if snap["results"]["alive"] else 0.0)
    yield counter("linecal_console_messages_dropped", "Station messages dropped: outside the line's station list, "
                  "or naming another station than their key's", view.dropped)
