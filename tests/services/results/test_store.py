"""The results store: atomic unit directories, idempotent, nothing outside the results directory; on either
record database."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.results.store import StoreWriteError
from shared.errors import DataError
from tests.record_db import RecordDb
from tests.shared.test_records import _record


def test_store_is_atomic_and_idempotent(record_db: RecordDb, tmp_path: Path) -> None:
    store = record_db.store(tmp_path)
    rec = _record()
    written, path = store.store(rec, {"accelMagData.csv": b"ax,ay,az\n1,2,3\n"})
    assert written and path == tmp_path / "U1" / "r1"
    assert (path / "calibration.json").exists() and (path / "accelMagData.csv").read_bytes().startswith(b"ax")
    again, _ = store.store(rec, {"accelMagData.csv": b"different"})
    assert not again and (path / "accelMagData.csv").read_bytes().startswith(b"ax")  # not written twice
    assert [r.run_id for r in store.list("U1")] == ["r1"]
    assert store.latest("U1") == rec
    assert store.latest("nobody") is None


def test_a_failed_write_leaves_no_half_directory(
        record_db: RecordDb, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = record_db.store(tmp_path)
    calls = 0
    real_fsync = os.fsync

    def failing_fsync(fd: int) -> None:
        nonlocal calls
        calls += 1
        if calls == 2:
            raise OSError(28, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(StoreWriteError, match="No space left on device; free space"):
        store.store(_record(), {"a.csv": b"1", "b.csv": b"2"})
    assert list((tmp_path / "U1").iterdir()) == []  # neither the unit directory nor a temporary one
    assert store.list() == []


@pytest.mark.parametrize("serial", ["../escape", "..", "a/b", "/abs", ".hidden"])
def test_serials_cannot_leave_the_results_directory(record_db: RecordDb, tmp_path: Path, serial: str) -> None:
    store = record_db.store(tmp_path / "out")
    with pytest.raises(DataError):
        store.store(_record(unit_serial=serial), {})
    assert not (tmp_path / "escape").exists()


def test_file_names_are_checked(record_db: RecordDb, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not allowed"):
        record_db.store(tmp_path).store(_record(), {"../x.csv": b""})


@pytest.mark.parametrize("serial", ["abc\n", "IMÜ-1", "x" * 10_000, "", "IMU 0044", "a\x00b"],
                         ids=lambda s: repr(s)[:24])
def test_every_serial_outside_the_rule_is_refused(record_db: RecordDb, tmp_path: Path, serial: str) -> None:
    store = record_db.store(tmp_path / "out")
    with pytest.raises(DataError, match="not a valid unit serial"):
        store.store(_record(unit_serial=serial), {})
    assert [p.name for p in (tmp_path / "out").iterdir()] == ([] if record_db.postgres else ["index.sqlite"])
    assert store.list() == []


def test_a_long_run_id_from_a_long_station_name_is_stored(record_db: RecordDb, tmp_path: Path) -> None:
    run_id = "s" * 64 + "-20250101T000000-abcdef"  # a 64-character station name is allowed
    written, path = record_db.store(tmp_path).store(_record(run_id=run_id), {})
    assert written and path.name == run_id


def test_which_serials_passed_is_one_query(record_db: RecordDb, tmp_path: Path) -> None:
    from shared.records import Verdict

    store = record_db.store(tmp_path)
    for serial, run_id, verdict in (("U1", "r1", Verdict.FAIL), ("U1", "r2", Verdict.PASS), ("U2", "r1", Verdict.FAIL)):
        store.store(_record().model_copy(update={"unit_serial": serial, "run_id": run_id, "verdict": verdict}), {})
    asked: list[list[str]] = []
    real = store.db.passed
    store.db.passed = lambda serials: asked.append(list(serials)) or real(serials)  # type: ignore[method-assign]
    assert store.passed(["U1", "U2", "U3"]) == {"U1"}
    assert asked == [["U1", "U2", "U3"]]  # one query of the back-end for the whole batch
    assert store.passed([]) == set()
    with pytest.raises(DataError, match="at most 256"):
        store.passed([f"U{i}" for i in range(257)])
    store.close()
