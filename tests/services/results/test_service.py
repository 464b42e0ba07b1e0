"""The results service over the bus: its Zenoh callbacks only queue work; records are acknowledged once
durably stored; the queue is bounded; plots are drawn in worker processes."""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from services.results.service import ResultsService
from services.results.store import PLOTS_PENDING, RECORD_FILE, ResultStore
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck, StoreRequest
from tests.record_db import RecordDb
from tests.services.results.units import store_request

KEYS = LineKeys("l")


@pytest.fixture
def blocked_store(monkeypatch: pytest.MonkeyPatch) -> Iterator[threading.Event]:
    """Every store waits for the test's go: a slow disk the callbacks must not wait for."""
    go = threading.Event()
    real = ResultStore.store

    def slow(self: ResultStore, *args: object, **kwargs: object) -> object:
        assert go.wait(30), "the test never let the store go on"
        return real(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ResultStore, "store", slow)
    yield go
    go.set()


def _ask_store(session: zenoh.Session, req: StoreRequest, out: Path, answers: queue.Queue[tuple[str, bool]]) -> None:
    """Send a store request without waiting; on its answer, note the status and whether the record was on disk."""

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            ack = StoreAck.model_validate_json(reply.ok.payload.to_bytes())
            answers.put((ack.status, (Path(ack.path) / RECORD_FILE).exists()))
        else:
            answers.put(("error: " + reply.err.payload.to_string(), False))

    session.get(KEYS.results_store, on_reply, payload=req.model_dump_json().encode(), timeout=30.0)


def test_callbacks_do_not_wait_for_the_disk_and_acks_follow_durable_storage(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session],
        blocked_store: threading.Event) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=False))
    asker = client()
    answers: queue.Queue[tuple[str, bool]] = queue.Queue()
    try:
        _ask_store(asker, store_request("U1"), tmp_path, answers)
        # the store is stuck on its disk, yet a look-up is answered
        replies = list(asker.get(KEYS.results_latest("U1"), timeout=10.0))
        assert replies and replies[0].err is not None and b"no calibration" in replies[0].err.payload.to_bytes()
        assert answers.empty()  # not acknowledged before it is stored
        blocked_store.set()
        assert answers.get(timeout=30) == ("stored", True)
    finally:
        service.close()


def test_a_full_queue_answers_busy_at_once_and_loses_nothing(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session],
        blocked_store: threading.Event) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=False, queue_size=2))
    asker = client()
    answers: queue.Queue[tuple[str, bool]] = queue.Queue()
    try:
        for i in range(4):
            _ask_store(asker, store_request(f"U{i}"), tmp_path, answers)
        busy = [answers.get(timeout=10) for _ in range(2)]  # one being stored, one waiting: the others refused
        assert all(status.startswith("error: ") and "busy" in status for status, _ in busy), busy
        blocked_store.set()
        assert sorted(answers.get(timeout=30) for _ in range(2)) == [("stored", True)] * 2
        assert service.counters["busy"] == 2
    finally:
        service.close()


def test_plots_are_drawn_in_worker_processes_and_a_failed_plot_keeps_the_record(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=True, plot_processes=2))
    asker = client()
    answers: queue.Queue[tuple[str, bool]] = queue.Queue()
    try:
        good = store_request("U1")
        broken = store_request("U2")
        files = dict(broken.files)
        files["gyroXData.csv"] = "t_s,gx\n0,1\n"  # no gy, gz, target_deg: its plot fails
        _ask_store(asker, good, tmp_path, answers)
        _ask_store(asker, StoreRequest(record=broken.record, files=files), tmp_path, answers)
        assert [answers.get(timeout=60) for _ in range(2)] == [("stored", True)] * 2
        assert service.wait_plots(60)
        assert service.plot_pids and os.getpid() not in service.plot_pids
        u1 = next((tmp_path / "out" / "U1").iterdir())
        assert sorted(p.name for p in u1.glob("*.png")) == ["accel.png", "gyroX.png", "gyroY.png", "gyroZ.png",
                                                            "mag.png"]
        u2 = next((tmp_path / "out" / "U2").iterdir())
        assert (u2 / RECORD_FILE).exists() and not list(u2.glob("*.png"))
        assert service.counters["plot_errors"] == 1 and service.counters["units_plotted"] == 1
        assert not list((tmp_path / "out").glob(f"*/*/{PLOTS_PENDING}"))
    finally:
        service.close()


def test_plots_a_stop_interrupted_are_drawn_at_the_next_start(record_db: RecordDb, tmp_path: Path,
                                                              client: Callable[[], zenoh.Session]) -> None:
    store = record_db.store(tmp_path / "out")
    req = store_request("U7")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()}, plots_pending=True)
    store.close()
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=True, plot_processes=1))
    try:
        assert service.wait_plots(60)
        assert len(list(unit.glob("*.png"))) == 5 and not (unit / PLOTS_PENDING).exists()
    finally:
        service.close()
