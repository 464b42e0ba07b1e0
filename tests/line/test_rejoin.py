"""A station that leaves the bus: back within the rejoin grace, its runs go on; started again after a crash,
its run is failed as soon as it is back, since what its retention says shows it does not make that run."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from linecal.inprocess import InProcessLine
from shared.wire.results import RunReport
from stations.link import StationLink
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import crash_after


def _report_of(line: InProcessLine, station: str, timeout_s: float = 60.0) -> RunReport:
    while True:
        rep = line.monitor.reports.get(timeout=timeout_s)
        if rep.station == station:
            return rep


def test_a_station_killed_mid_run_and_started_again_has_its_run_failed_once_it_is_back(
        make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False, rejoin_grace_s=600.0)  # it is its return that ends the run, not a timer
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
        assert line.solver.status()["runs_in_progress"] == []
    finally:
        for link in again:
            link.close()
