"""The results index's rows chained by hash: appended only, a run stored twice is one row (on either record
database), an index of the format before chaining is migrated by its writer (and named by ``verify`` until it
is; SQLite's alone had that format), a later one refused."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from linecal.cli import main
from services.results.index import INDEX_VERSION, chained_rows
from services.results.store import INDEX_FILE, ResultStore
from shared.chain import GENESIS, canonical_json, chain_hash
from shared.errors import DataError, LinecalError
from tests.record_db import RAW_ERRORS, RecordDb
from tests.services.results.test_verify import DATA
from tests.shared.test_records import _record

#: The index as linecal wrote it before its rows were chained (format 0: no user_version).
_UNCHAINED = (
    """CREATE TABLE calibrations (
        unit_serial TEXT NOT NULL, run_id TEXT NOT NULL, station TEXT NOT NULL, line TEXT NOT NULL,
        verdict TEXT NOT NULL, ended_at TEXT NOT NULL, path TEXT NOT NULL, stored_at TEXT NOT NULL,
        PRIMARY KEY (unit_serial, run_id))""",
    """CREATE TABLE files (
        unit_serial TEXT NOT NULL, run_id TEXT NOT NULL, name TEXT NOT NULL, sha256 TEXT NOT NULL,
        PRIMARY KEY (unit_serial, run_id, name))""",
)


def _rows(out: Path) -> list[tuple[int, str, str, str]]:
    db = sqlite3.connect(out / INDEX_FILE)
    try:
        return [(r.seq, r.unit_serial, r.prev, r.hash) for r in chained_rows(db)]
    finally:
        db.close()


def test_rows_are_chained_and_a_run_stored_again_adds_none(record_db: RecordDb, tmp_path: Path) -> None:
    with record_db.store(tmp_path) as store:
        store.store(_record(), {"accelMagData.csv": DATA})
        store.store(_record(unit_serial="U2", run_id="r2"), {})
        assert store.store(_record(), {"accelMagData.csv": DATA})[0] is False
        rows, _ = store.snapshot()
    assert [(r.seq, r.unit_serial) for r in rows] == [(1, "U1"), (2, "U2")]
    assert rows[0].prev == GENESIS and rows[1].prev == rows[0].hash
    assert rows[1].hash == chain_hash(rows[0].hash, rows[1].body())
    filed = rows[0].filed()
    assert filed is not None and set(filed) == {"accelMagData.csv", "calibration.json"}
    assert rows[0].digests == canonical_json(filed)
    assert record_db.format(tmp_path) == INDEX_VERSION
    for statement in ("UPDATE calibrations SET verdict = 'PASS' WHERE {scope}",
                      "DELETE FROM calibrations WHERE seq = 1 AND {scope}"):
        with pytest.raises(RAW_ERRORS, match="append-only"), record_db.raw(tmp_path, "calibrations") as run:
            run(statement)


def test_an_index_lost_after_filing_is_rebuilt_as_a_new_chained_row(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.store(_record(), {"accelMagData.csv": DATA})
    (tmp_path / INDEX_FILE).unlink()
    with ResultStore(tmp_path) as store:
        assert store.store(_record(), {"accelMagData.csv": DATA})[0] is False  # from its files on disk
        assert store.verify().problems == []
    assert [r[:2] for r in _rows(tmp_path)] == [(1, "U1")]


def _unchained_index(out: Path) -> None:
    """Two units filed by the linecal before chained rows: the index and files as it left them."""
    with ResultStore(out) as store:
        store.store(_record(), {"accelMagData.csv": DATA})
        store.store(_record(unit_serial="U2", run_id="r2"), {})
        rows, kept = store.snapshot()
    (out / INDEX_FILE).unlink()
    db = sqlite3.connect(out / INDEX_FILE)
    with db:
        for statement in _UNCHAINED:
            db.execute(statement)
        for i, r in enumerate(rows):
            db.execute("INSERT INTO calibrations VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                       (r.unit_serial, r.run_id, r.station, r.line, r.verdict, r.ended_at, r.path,
                        f"2025-01-0{i + 1}T00:00:00+00:00"))
        for (serial, run_id), digests in kept.items():
            if serial == "U1":  # U2 was filed before digests were kept
                db.executemany("INSERT INTO files VALUES (?, ?, ?, ?)",
                               [(serial, run_id, n, d) for n, d in digests.items()])
    db.close()


def test_an_unchained_index_is_read_named_by_verify_and_migrated_by_its_writer(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _unchained_index(tmp_path)
    with ResultStore(tmp_path, create=False) as store:  # look-ups read it as it is, and leave it so
        assert [r.unit_serial for r in store.list()] == ["U1", "U2"]
        with pytest.raises(DataError, match=r"format 0, from before its rows were chained: start the results "
                                            r"service on it once, or run `linecal results migrate --out "):
            store.snapshot()
    assert main(["results", "verify", "--out", str(tmp_path), "--allow-unsigned"]) == 2
    assert "linecal results migrate" in capsys.readouterr().err
    assert main(["results", "migrate", "--out", str(tmp_path)]) == 0
    assert f"format {INDEX_VERSION} (rows chained): 2 row(s)" in capsys.readouterr().out
    rows = _rows(tmp_path)
    assert [r[:2] for r in rows] == [(1, "U1"), (2, "U2")]  # in the order they were filed
    assert main(["results", "verify", "--out", str(tmp_path), "--allow-unsigned"]) == 1
    lines = capsys.readouterr().out.splitlines()
    # U1 keeps the digests it was filed with; U2 had none to keep, and says so
    assert lines == ["unit U2 run r2: digest: index row 2 kept no digest of calibration.json (filed before digests "
                     "were kept)",
                     "unit U2 run r2: file: unrecorded: U2/r2 (no digests kept (filed before they were))"]
    with ResultStore(tmp_path) as store:  # a writer opens a migrated index as it is
        store.store(_record(unit_serial="U3", run_id="r3"), {})
    assert [r[:2] for r in _rows(tmp_path)] == [(1, "U1"), (2, "U2"), (3, "U3")]


def test_the_writer_migrates_when_it_opens_the_index(tmp_path: Path) -> None:
    _unchained_index(tmp_path)
    with ResultStore(tmp_path) as store:
        assert store.index_version == INDEX_VERSION
    assert len(_rows(tmp_path)) == 2


def test_an_index_of_a_later_format_is_refused(record_db: RecordDb, tmp_path: Path) -> None:
    record_db.store(tmp_path).close()
    newer = record_db.set_format(tmp_path, record_db.format(tmp_path) + 1)
    for create in (False, True):
        with pytest.raises(LinecalError, match=f"{newer}, newer than this linecal (reads|knows).*upgrade"):
            record_db.store(tmp_path, create=create).list()
