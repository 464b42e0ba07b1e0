"""The adopter's answers to what a station lists: a station started again while the solver holds its run for
the verification lists the run as ``verifying``, and is sent the run's ``fitted`` report again (it may have
missed it while it was down), so that it can write and verify the units."""

from __future__ import annotations

import queue
from collections.abc import Callable
from pathlib import Path

import zenoh

from services.solver.fitting import BatchFitter, FitSettings
from services.solver.service import SolverConfig, SolverService
from shared.wire.keys import LineKeys
from shared.wire.results import RunReport
from stations.link import StationLink
from stations.retention import RetentionConfig
from tests.services.solver.test_verification_replay import LINE, RUN, STATION, _run_messages


def test_a_station_started_again_in_its_verification_is_sent_the_fit_again(
        client: Callable[[], zenoh.Session], tmp_path: Path, fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    keys = LineKeys(LINE)
    kept = RetentionConfig(dir=tmp_path / "retention")
    fitted: queue.Queue[RunReport] = queue.Queue()
    watcher = client()

    def on_report(sample: zenoh.Sample) -> None:
        report = RunReport.model_validate_json(sample.payload.to_bytes())
        if report.status == "fitted":
            fitted.put(report)

    sub = watcher.declare_subscriber(keys.solver_reports, on_report)
    solver = SolverService(client(), SolverConfig(line=LINE, warm_poses=45, batch_window_s=0.0),
                           fitter_for(FitSettings()))
    station = StationLink(client(), LINE, STATION, kept)
    again: StationLink | None = None
    try:
        _run_messages(station, verified=False)  # the routine is done; the station waits for the fit
        first = fitted.get(timeout=60)
        assert first.units[0].parameters is not None
        assert [(r.run_id, r.state) for r in station.retention.listing()] == [(RUN, "verifying")]
        station.close()  # killed in the wait: its runs stay on disk
        again = StationLink(client(), LINE, STATION, kept)  # on the bus again: the solver looks at its runs
        repeated = fitted.get(timeout=60)
        assert repeated.run_id == RUN and repeated.units == first.units and repeated.worker == solver.worker
        assert solver.status()["fitted_reports_repeated"] >= 1
        assert again.wait_run_report(RUN, 30, final=False) is not None
    finally:
        sub.undeclare()
        solver.close()
        if again is not None:
            again.close()
