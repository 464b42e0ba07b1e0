"""Spool file names are built from run ids and serials: a serial outside the rule never names a file."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from services.solver.delivery import Delivery
from shared.wire.results import StoreRequest
from tests.shared.test_records import _record

BAD = ["../../../escaped", "a/b", "", "x" * 10_000, "IMÜ-1", "abc\n", "..", "IMU 0044"]


@pytest.mark.parametrize("serial", BAD, ids=lambda s: repr(s)[:24])
def test_a_bad_serial_is_refused_at_submit_and_writes_no_file(tmp_path: Path, serial: str,
                                                              client: Callable[[], zenoh.Session]) -> None:
    spool = tmp_path / "a" / "b" / "spool"
    d = Delivery(client(), "l", spool, timeout_s=0.2, max_backoff_s=0.2)
    try:
        d.submit(StoreRequest(record=_record(unit_serial=serial), files={}))
        assert d.counters["rejected"] == 1 and d.pending == 0
    finally:
        d.close()
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


def test_a_bad_run_id_is_refused_too(tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    d = Delivery(client(), "l", tmp_path / "spool", timeout_s=0.2)
    try:
        d.submit(StoreRequest(record=_record(run_id="../r"), files={}))
        assert d.counters["rejected"] == 1
    finally:
        d.close()
    assert list((tmp_path / "spool").iterdir()) == []
