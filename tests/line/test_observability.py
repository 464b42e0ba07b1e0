"""The line watched from the plant's systems, on a real in-process line: the solver's, the results service's
and the console's metrics endpoints scraped over real HTTP during and after a run (units filed, the fit
latency histogram counted, per-station gauges from the stations' states), their health and readiness, every
name each service declares exported (and so the dashboard's) on its scrape, and every filed record pushed to
a real HTTP receiver standing in for the MES, each accepted once."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from linecal.console.config import ConsoleConfig
from linecal.console.metrics import EXPORTED as CONSOLE
from linecal.console.server import Console
from services.metrics.config import MetricsConfig
from services.metrics.endpoint import MetricsEndpoint
from services.metrics.families import sample_names
from services.results.mes_config import MesConfig
from services.results.mes_outbox import record_id
from services.results.metrics import EXPORTED as RESULTS
from services.results.service import ResultsConfig
from services.solver.config import SolverConfig
from services.solver.metrics import EXPORTED as SOLVER
from shared.bus import BusConfig
from tests.conftest import free_port
from tests.deploy.test_dashboard import _dashboard_names
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import acked, records, reports
from tests.services.metrics.http_get import http_get
from tests.services.results.mes_receiver import MesReceiver

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]
ON = MetricsConfig(enabled=True)  # loopback, any free port


def scrape(endpoint: MetricsEndpoint) -> tuple[set[str], Samples]:
    """The family names and every sample (name and labels -> value) of one real GET of ``/metrics``."""
    status, text = http_get(endpoint.url + "metrics")
    assert status == 200, text
    families = list(text_string_to_metric_families(text))
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in families for s in f.samples}
    # the text format's parser takes a counter's or histogram's `_created` series for a family of its own
    return {f.name for f in families if not f.name.endswith("_created")}, samples


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def scrape_until(endpoint: MetricsEndpoint, check: Callable[[Samples], bool], timeout_s: float = 60.0) -> Samples:
    """Scrape until ``check`` holds (counters follow the acknowledgements from other threads)."""
    deadline = time.monotonic() + timeout_s
    pace = threading.Event()  # never set: a poll's pace, as Prometheus scrapes, bounded by the deadline
    while True:
        _, samples = scrape(endpoint)
        if check(samples) or time.monotonic() > deadline:
            return samples
        pace.wait(0.1)


def test_the_line_seen_by_prometheus_and_the_mes(make_line: Callable[..., Any], tmp_path: Path) -> None:
    mes = MesReceiver(free_port())
    mes.start()
    line = make_line(plots=False, solver=SolverConfig(grace_s=3.0, metrics=ON),
                     results_settings=ResultsConfig(metrics=ON, mes=MesConfig(url=mes.url, retry_first_s=0.05)))
    console = Console(ConsoleConfig(line=line.line, bus=BusConfig(connect=[line.endpoint]), results_dir=line.out,
                                    port=0, metrics=ON), accounts=None)
    try:
        console.start()
        assert line.solver.endpoint is not None and line.results is not None and line.results.endpoint is not None
        assert console.endpoint is not None
        endpoints = {"solver": line.solver.endpoint, "results": line.results.endpoint, "console": console.endpoint}
        for ep in endpoints.values():
            assert ep.host == "127.0.0.1"
            assert http_get(ep.url + "healthz") == (200, "ok\n")
        for i in range(2):
            line.add_station(f"g{i}", slots=2, time_scale=TIME_SCALE, seed=40 + i)
        outcomes = line.run_all(close_after=True)
        assert all(o.completed for o in outcomes.values()), outcomes
        assert all(r.status == "fitted" for r in reports(line, 2).values())
        acked(line, 4)
        recs = records(line.out)
        assert len(recs) == 4

        solver = scrape_until(endpoints["solver"],
                              lambda s: value(s, "linecal_solver_units_total", outcome="filed") == 4)
        assert value(solver, "linecal_solver_units_total", outcome="filed") == 4
        assert value(solver, "linecal_solver_runs_total", outcome="filed") == 2
        assert value(solver, "linecal_solver_fit_latency_seconds_count") == 2  # one per run
        assert value(solver, "linecal_solver_fit_latency_seconds_bucket", le="+Inf") == 2
        assert value(solver, "linecal_solver_cycle_seconds_count") == 2
        assert value(solver, "linecal_solver_batch_fit_seconds_count") >= 1
        assert value(solver, "linecal_solver_units_fitted_by_verdict_total", verdict="PASS") == 4
        assert value(solver, "linecal_solver_blocks_total", kind="received") > 0
        assert value(solver, "linecal_solver_fatal") == 0

        results = scrape_until(endpoints["results"], lambda s: value(s, "linecal_results_mes_pushes_total",
                                                                     outcome="accepted") == 4)
        assert value(results, "linecal_results_units_filed_total", verdict="PASS") == 4
        assert value(results, "linecal_results_store_seconds_count") == 4
        assert value(results, "linecal_results_store_requests_total", outcome="stored") == 4
        assert value(results, "linecal_results_mes_outbox_records") == 0
        assert 0 < value(results, "linecal_results_disk_used_ratio") <= 1

        # per-station gauges from the stations' states on the bus, through the console's one port
        console_samples = scrape_until(endpoints["console"], lambda s: all(
            ("linecal_station_retention_runs", (("station", f"g{i}"),)) in s for i in range(2)))
        for i in range(2):
            assert ("linecal_station_up", (("station", f"g{i}"),)) in console_samples
            assert value(console_samples, "linecal_station_device_reopens_total", station=f"g{i}", outcome="ok") == 0
            assert ("linecal_station_retention_bytes", (("station", f"g{i}"),)) in console_samples
        assert value(console_samples, "linecal_console_results_alive") == 1

        # every family each service declares is on its scrape, and nothing undeclared: the dashboard's names
        # (checked against the declarations) are what a real scrape shows
        scraped: set[str] = set()
        for who, declared in (("solver", SOLVER), ("results", RESULTS), ("console", CONSOLE)):
            names, samples = scrape(endpoints[who])
            assert names == set(declared), (who, names ^ set(declared))
            scraped |= {name for name, _ in samples}
        assert _dashboard_names() - {"up"} <= scraped | sample_names({**SOLVER, **RESULTS, **CONSOLE})
        for who, ep in endpoints.items():
            assert http_get(ep.url + "readyz") == (200, "ready\n"), who

        # the MES got every filed record once, named by its id
        assert mes.wait(lambda r: len(r.accepted) == 4)
        assert set(mes.accepted) == {record_id(r) for r in recs}
        assert all(n == 1 for n in mes.accepted.values())
        assert not mes.mismatched
    finally:
        console.close()
        mes.stop()
