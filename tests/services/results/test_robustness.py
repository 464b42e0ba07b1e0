"""The results service when things go wrong: its errors are answered (never a Zenoh callback traceback), a
directory it cannot write is refused at start in one line, a full disk is survived, a read-only one ends the
service, a killed writer's temporaries are swept, and look-ups never serve a record whose file is gone."""

from __future__ import annotations

import queue
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from services.results.service import ResultsConfig, ResultsService
from services.results.store import (
    PLOT_FILE_MODE,
    RECORD_FILE,
    UNIT_DIR_MODE,
    ResultStore,
    StoreWriteError,
    draw_plots,
)
from shared.errors import DataError
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck
from tests.conftest import free_port
from tests.faults.mounts import fill, make_read_only, tmpfs
from tests.record_db import RecordDb
from tests.services.results.units import store_request

KEYS = LineKeys("l")
#: Room for the index and one unit's directory on the small disk (a store request is about 100 KiB).
TMPFS_BYTES = 1024 * 1024


def _store(session: zenoh.Session, payload: bytes) -> StoreAck | str:
    """One store request: its acknowledgement, or the error text it was answered with."""
    answers: queue.Queue[StoreAck | str] = queue.Queue()

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            answers.put(StoreAck.model_validate_json(reply.ok.payload.to_bytes()))
        elif reply.err is not None:
            answers.put("error: " + reply.err.payload.to_string())

    # until the service's queryable has reached the asker (a first query may find nobody)
    for _ in range(6):
        session.get(KEYS.results_store, on_reply, payload=payload, timeout=10.0)
        try:
            return answers.get(timeout=10.0)
        except queue.Empty:
            continue
    raise AssertionError("the results service never answered")


def _payload(serial: str) -> bytes:
    return store_request(serial).model_dump_json().encode()


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs, unmounted at the end."""
    with tmpfs(tmp_path / "disk", TMPFS_BYTES) as disk:
        yield disk


def test_unit_directories_are_readable_by_everyone(record_db: RecordDb, tmp_path: Path) -> None:
    store = record_db.store(tmp_path / "out")
    req = store_request("U1")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()})
    store.close()
    assert stat.S_IMODE(unit.stat().st_mode) == UNIT_DIR_MODE == 0o755
    assert draw_plots(unit, 9.81, 1.0, store.place) == 6  # five plots and the report page
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in unit.iterdir()}
    assert set(modes.values()) == {PLOT_FILE_MODE} == {0o644}, modes  # the plots too, not 0600


def test_a_killed_writers_temporaries_are_swept_at_start(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    out = tmp_path / "out"
    store = record_db.store(out)
    req = store_request("U1")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()})
    store.close()
    half = out / "U2" / ".run-1.k3j2_x"  # a unit directory being written when the service was killed
    half.mkdir(parents=True)
    (half / RECORD_FILE).write_text("{")
    plot_tmp = unit / ".accel.png.8s7d.tmp"  # an atomic write of a plot, interrupted
    plot_tmp.write_bytes(b"\x89PNG")
    service = ResultsService(client(), record_db.config(line="l", out=out, plots=False))
    service.close()
    assert not half.exists() and not plot_tmp.exists()
    assert (unit / RECORD_FILE).is_file() and (out / "U2").is_dir()  # what was filed stays


def test_a_look_up_never_serves_a_record_whose_file_is_gone(record_db: RecordDb, tmp_path: Path) -> None:
    store = record_db.store(tmp_path / "out")
    for run in ("run-1", "run-2"):
        req = store_request("U1", run_id=run)
        store.store(req.record, {k: v.encode() for k, v in req.files.items()})
    found = store.latest_file("U1")
    assert found is not None
    found[1].unlink()
    with pytest.raises(DataError, match="missing; run `linecal results verify`"):
        store.latest_file("U1")
    store.close()


def test_an_unexpected_error_is_answered_and_the_writer_goes_on(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session],
        monkeypatch: pytest.MonkeyPatch) -> None:
    real = ResultStore.store
    calls: list[str] = []

    def once_broken(self: ResultStore, *args: object, **kwargs: object) -> object:
        calls.append("x")
        if len(calls) == 1:
            raise RuntimeError("a bug in the store")
        return real(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ResultStore, "store", once_broken)
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=False))
    asker = client()
    try:
        first = _store(asker, _payload("U1"))
        assert isinstance(first, str) and "RuntimeError: a bug in the store" in first
        second = _store(asker, _payload("U1"))
        assert isinstance(second, StoreAck) and second.status == "stored"
        assert not service.failed.is_set()
    finally:
        service.close()


@pytest.mark.parametrize("payload", [b"\xff\xfe garbage", b'{"record": 1}', b"[]", b""])
def test_malformed_requests_are_rejected_with_a_reason(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session], payload: bytes) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=False))
    try:
        ack = _store(client(), payload)
        assert isinstance(ack, StoreAck) and ack.status == "rejected" and ack.reason.startswith("invalid store")
    finally:
        service.close()
    assert not list((tmp_path / "out").glob("*/*"))


def test_a_request_over_the_size_limit_is_refused_before_it_is_queued(
        record_db: RecordDb, tmp_path: Path, client: Callable[[], zenoh.Session]) -> None:
    payload = _payload("U1")
    service = ResultsService(client(), record_db.config(line="l", out=tmp_path / "out", plots=False,
                                                     max_request_bytes=len(payload)))
    asker = client()
    try:
        over = _store(asker, payload + b" ")
        assert isinstance(over, str) and f"{len(payload) + 1} bytes, at most {len(payload)}" in over
        at_limit = _store(asker, payload)
        assert isinstance(at_limit, StoreAck) and at_limit.status == "stored"
    finally:
        service.close()
    assert ResultsConfig().max_request_bytes == 16 * 1024 * 1024


def test_a_full_disk_is_answered_and_survived(
        record_db: RecordDb, small_disk: Path, client: Callable[[], zenoh.Session]) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=small_disk / "out", plots=False))
    asker = client()
    try:
        filled = fill(small_disk)
        full = _store(asker, _payload("U1"))
        assert isinstance(full, str) and "No space left on device" in full and "free space" in full
        assert not service.failed.is_set()  # space may come back: the service goes on
        assert not [p for p in (small_disk / "out").rglob("*") if p.name.startswith(".run")]
        filled.unlink()
        again = _store(asker, _payload("U1"))
        assert isinstance(again, StoreAck) and again.status == "stored"
    finally:
        service.close()


def test_a_directory_turned_read_only_ends_the_service(record_db: RecordDb, small_disk: Path,
                                                      client: Callable[[], zenoh.Session]) -> None:
    service = ResultsService(client(), record_db.config(line="l", out=small_disk / "out", plots=False))
    asker = client()
    try:
        make_read_only(small_disk / "out")
        answer = _store(asker, _payload("U1"))
        assert isinstance(answer, str) and "Read-only file system" in answer and "writable" in answer
        assert service.failed.is_set() and "Read-only" in service.failure
    finally:
        service.close()


def _start_results(out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "linecal", "results", "--out", str(out),
                           "--connect", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True,
                          timeout=60, check=False)


def test_a_service_on_a_read_only_directory_says_so_in_one_line_and_exits(small_disk: Path) -> None:
    (small_disk / "out").mkdir()
    make_read_only(small_disk / "out")
    done = _start_results(small_disk / "out")
    assert done.returncode == 2, done
    assert "Traceback" not in done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not writable" in lines[0] and "results.toml" in lines[0], lines


def test_a_service_on_a_directory_it_cannot_create_says_so_in_one_line_and_exits(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    done = _start_results(tmp_path / "a-file" / "results")
    assert done.returncode == 2, done
    assert "Traceback" not in done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot create the results directory" in lines[0], lines


def test_a_service_started_on_a_full_disk_starts_and_files_once_there_is_space(
        record_db: RecordDb, small_disk: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A results service killed and started again while its disk is full must not stay down: its records wait
    (the solver sends them again) until the space is back."""
    out = small_disk / "out"
    record_db.store(out).close()
    filler = fill(small_disk)
    with caplog.at_level("WARNING", logger="linecal.results"):
        store = record_db.store(out)
    try:
        assert any("is full" in r.getMessage() and "free space" in r.getMessage() for r in caplog.records)
        req = store_request("U1")
        files = {k: v.encode() for k, v in req.files.items()}
        with pytest.raises(StoreWriteError, match="free space on the results disk") as refused:
            store.store(req.record, files)
        assert not refused.value.fatal
        filler.unlink()
        stored, path = store.store(req.record, files)
        assert stored and (path / RECORD_FILE).is_file()
    finally:
        store.close()
