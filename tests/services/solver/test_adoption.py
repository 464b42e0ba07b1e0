"""Adoption from the stations' retention, against a station that answers badly: one malformed answer costs
only its own run, the runs listed after it are still fetched."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable

import zenoh

from services.solver.fitting import BatchFitter, FitSettings
from services.solver.service import SolverConfig, SolverService
from shared.wire.keys import LineKeys
from shared.wire.messages import RunAborted
from shared.wire.results import RetainedRun, RetainedRuns

LINE = "ad"
KEYS = LineKeys(LINE)
STATION = "st"


def test_a_malformed_replay_costs_only_its_run_and_the_sweep_goes_on(
        client: Callable[[], zenoh.Session], fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    asked: queue.Queue[str] = queue.Queue()
    listing = RetainedRuns(station=STATION, runs=[
        RetainedRun(run_id=rid, complete=True, messages=1, size_bytes=100) for rid in ("st-bad", "st-good")])
    aborted = RunAborted(run_id="st-good", ended_at="t", reason="operator").model_dump_json().encode()

    def answer(query: zenoh.Query) -> None:  # a station whose replay of one run has a list for its place
        key = str(query.key_expr)
        if key.endswith("/runs"):
            query.reply(KEYS.station_runs(STATION), listing.model_dump_json().encode())
            return
        rid = key.rsplit("/", 1)[-1]
        asked.put(rid)
        place = [0, 1, "events"] if rid == "st-bad" else {"i": 0, "n": 1, "kind": "events"}
        query.reply(key, aborted if rid == "st-good" else b"{}", attachment=json.dumps(place).encode())

    station = client()
    runs = station.declare_queryable(KEYS.station(STATION, "runs/**"), answer)
    solver = SolverService(client(), SolverConfig(line=LINE, warm_poses=9, adopt_interval_s=600),
                           fitter_for(FitSettings()))
    try:
        got = [asked.get(timeout=60), asked.get(timeout=60)]
        assert got == ["st-bad", "st-good"]
        # the good run was fetched and taken in: its abort fails it; the bad one is counted, not fatal
        assert solver.intake.wait_until(lambda: solver.status()["runs_failed"] == 1, 30), solver.status()
        status = solver.status()
        assert status["runs_fetched"] == 1 and status["fetches_failed"] == 1
        assert solver.intake.rejected["replay"] == 1 and status["fatal"] is None
    finally:
        solver.close()
        runs.undeclare()
