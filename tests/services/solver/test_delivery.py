"""Records wait in the solver's spool until the results service acknowledges them, across a restart."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import zenoh

from services.results.service import ResultsConfig, ResultsService
from services.solver.delivery import Delivery
from shared.wire.results import StoreRequest
from tests.shared.test_records import _record


def test_spooled_records_survive_a_solver_restart(tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    spool = tmp_path / "spool"
    first = Delivery(client(), "l", spool, timeout_s=0.5, max_backoff_s=0.5)
    first.submit(StoreRequest(record=_record(), files={"accelMagData.csv": "ax,ay,az\n1,2,3\n"}))
    assert first.wait_until(lambda: first.counters["retries"] >= 1, 10)  # nobody acknowledges yet
    first.close()  # the solver stops (or crashes) with the record unacknowledged
    assert len(list(spool.glob("*.json"))) == 1
    results = ResultsService(client(), ResultsConfig(line="l", out=tmp_path / "out", plots=False))
    second = Delivery(client(), "l", spool, timeout_s=5.0)
    try:
        assert second.wait_until(lambda: second.counters["acked"] == 1, 30), second.counters
        assert list(spool.glob("*.json")) == []
        assert (tmp_path / "out" / "U1" / "r1" / "calibration.json").exists()
    finally:
        second.close()
        results.close()
