"""Spool file names are built from run ids and serials: a serial outside the rule never names a file."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from services.solver.delivery import Delivery
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck, StoreRequest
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


def test_several_records_are_in_flight_at_once(tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    """A results service that answers only once it holds 8 requests: a delivery sending one at a time would
    wait forever, so the plots of many units can be drawn in parallel."""
    held: list[zenoh.Query] = []
    lock = threading.Lock()

    def on_store(query: zenoh.Query) -> None:
        with lock:
            held.append(query)
            if len(held) < 8:
                return
            for q in held:
                req = StoreRequest.model_validate_json(q.payload.to_bytes())  # type: ignore[union-attr]
                ack = StoreAck(unit_serial=req.record.unit_serial, run_id=req.record.run_id, status="stored")
                q.reply(q.key_expr, ack.model_dump_json().encode())
                q.drop()
            held.clear()

    service = client()
    queryable = service.declare_queryable(LineKeys("l").results_store, on_store)
    d = Delivery(client(), "l", timeout_s=30.0, max_in_flight=8)
    try:
        for i in range(8):
            d.submit(StoreRequest(record=_record(unit_serial=f"U{i}"), files={}))
        assert d.wait_until(lambda: d.counters["acked"] == 8, 30), d.counters
    finally:
        d.close()
        queryable.undeclare()
