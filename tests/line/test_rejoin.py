"""A station that leaves the bus: back within the rejoin grace, its runs go on; started again after a crash,
its run is failed as soon as it is back, since what its retention says shows it does not make that run."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from linecal.inprocess import InProcessLine
from services.solver.config import SolverConfig
from shared.bus import BusConfig, open_session
from shared.wire.results import RunReport
from stations.link import StationLink
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import assert_matches_truth, crash_after, records


def _report_of(line: InProcessLine, station: str, timeout_s: float = 60.0) -> RunReport:
    while True:
        rep = line.monitor.reports.get(timeout=timeout_s)
        if rep.station == station:
            return rep


def test_a_station_killed_mid_run_and_started_again_has_its_run_failed_once_it_is_back(
        make_line: Callable[..., Any], caplog: pytest.LogCaptureFixture) -> None:
    # the station's return ends the run, not a timer
    line = make_line(plots=False, solver=SolverConfig(grace_s=3.0, rejoin_grace_s=600.0))
    dying = line.add_station("dies", slots=1, time_scale=TIME_SCALE, seed=2)
    again: list[StationLink] = []

    def crash_and_start_again() -> None:  # the process is gone; the service manager starts it again
        dying.session.close()
        again.append(StationLink(line.session(), line.line, "dies"))

    crash_after(dying, 10, crash_and_start_again)
    try:
        assert not dying.run(0).completed
        report = _report_of(line, "dies")
        assert report.status == "failed" and not report.aborted, report
        assert "came back on the bus without run" in report.reason and "it restarted" in report.reason
        status = line.solver.status()
        assert status["runs_in_progress"] == []
        assert status["runs_failed_latest"] == [{"station": "dies", "run_id": report.run_id, "reason": report.reason}]
        # the station started again says it too: nobody waits there for that run's report
        assert again[0].wait_run_report(report.run_id, 30) is not None
        assert f"run {report.run_id} of station dies (run before this station process started) failed" in caplog.text
    finally:
        for link in again:
            link.close()


def test_a_router_restarted_mid_run_costs_no_run(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False, solver=SolverConfig(grace_s=1.0))
    a = line.add_station("a", slots=2, time_scale=TIME_SCALE, seed=51)
    b = line.add_station("b", slots=1, time_scale=TIME_SCALE, seed=52)

    def restart_the_router() -> None:  # every session loses it; what is sent meanwhile reaches nobody
        line.router.close()
        line.router = open_session(BusConfig(mode="router", listen=[line.endpoint]))

    crash_after(a, 12, restart_the_router)
    outcomes = line.run_all()
    assert all(o.completed for o in outcomes.values()), outcomes
    for name, st in (("a", a), ("b", b)):
        report = st.agent.link.wait_run_report(outcomes[name].run_id, 120)
        assert report is not None and report.status == "filed", report
    recs = records(line.out)
    assert sorted(r.unit_serial for r in recs) == ["SIM-a-000-0", "SIM-a-000-1", "SIM-b-000-0"]
    for rec in recs:
        assert_matches_truth(line, rec)
        assert rec.verification is not None and not [c for c in rec.checks if c.failed]
