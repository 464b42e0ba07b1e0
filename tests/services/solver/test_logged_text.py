"""Free text that comes over the bus (an abort's reason, a malformed message's field names) is logged by the
solver escaped and bounded, on one line: a station cannot write a forged line into the solver's log."""

from __future__ import annotations

import json
import logging
import queue
from collections.abc import Callable

import pytest
import zenoh

from services.solver.service import SolverConfig, SolverService
from shared.wire.keys import LineKeys
from shared.wire.messages import RunAborted
from shared.wire.results import RunReport

LINE = "logtext"
FORGED = "operator\n2025-01-01 08:00:00,000 INFO    linecal.solver: run g1-run-0 filed\r\x1b[2J"


def test_an_abort_reason_and_a_bad_message_are_logged_escaped_on_one_line(
        client: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="linecal")
    keys = LineKeys(LINE)
    pub = client()
    reports: queue.Queue[RunReport] = queue.Queue()
    sub = pub.declare_subscriber(keys.solver_reports,
                                 lambda s: reports.put(RunReport.model_validate_json(s.payload.to_bytes())))
    solver = SolverService(client(), SolverConfig(line=LINE, warm_poses=9))
    try:
        bad = json.dumps({"type": "segment", "x\nFORGED LINE" * 200: 1})
        pub.put(keys.station("g1", "events"), bad)
        aborted = RunAborted(run_id="g1-run-1", ended_at="2025-01-01T08:00:00+00:00", reason=FORGED + "x" * 5000)
        pub.put(keys.station("g1", "events"), aborted.model_dump_json())
        report = reports.get(timeout=30)
        assert report.run_id == "g1-run-1" and report.aborted and FORGED in report.reason  # the data as it came
    finally:
        solver.close()
        sub.undeclare()
    logged = [r.getMessage() for r in caplog.records if r.name.startswith("linecal")]
    assert any("not fitted" in m and "operator\\n2025-01-01" in m for m in logged), logged
    assert any("rejected a message" in m for m in logged), logged
    assert not [m for m in logged if "\n" in m or "\r" in m or "\x1b" in m], logged
    assert max(len(m) for m in logged) < 2000  # bounded: 5000 characters of reason are not all written
