"""Records that can be checked later: the index keeps a sha256 of every filed file; ``results verify``
names each file changed, removed or added since filing, with its unit and run. These records are made by
hand and unsigned (``--allow-unsigned``), on either record database; ``test_integrity`` checks signed records of
the real line."""

from __future__ import annotations

from pathlib import Path

import pytest

from linecal.cli import main
from services.results.store import PLOTS_PENDING, FileProblem, sha256_hex
from tests.record_db import RecordDb
from tests.shared.test_records import _record

DATA = b"ax,ay,az\n1,2,3\n"


def _filed(record_db: RecordDb, tmp_path: Path) -> Path:
    store = record_db.store(tmp_path)
    store.store(_record(), {"accelMagData.csv": DATA, "gyroXData.csv": b"t,gx\n0,1\n"}, plots_pending=True)
    store.store(_record(unit_serial="U2", run_id="r2"), {"accelMagData.csv": DATA})
    store.close()
    return tmp_path


def _verify(record_db: RecordDb, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    code = main(["results", "verify", *record_db.verify_args(out), "--allow-unsigned"])
    return code, capsys.readouterr().out.splitlines()


def test_digests_are_kept_with_the_index_row(record_db: RecordDb, tmp_path: Path) -> None:
    out = _filed(record_db, tmp_path)
    with record_db.raw(out, "files") as run:
        kept = dict(run("SELECT name, sha256 FROM files WHERE unit_serial = 'U1' AND {scope}"))
    assert kept == {"accelMagData.csv": sha256_hex(DATA),
                    "gyroXData.csv": sha256_hex(b"t,gx\n0,1\n"),
                    "calibration.json": sha256_hex((out / "U1/r1/calibration.json").read_bytes())}
    assert PLOTS_PENDING not in kept  # a mark, not part of the record


def test_untouched_records_verify(record_db: RecordDb, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, lines = _verify(record_db, _filed(record_db, tmp_path), capsys)
    assert code == 0
    assert len(lines) == 1
    assert lines[0].startswith(f"all 2 record(s) in {tmp_path.resolve()} are as filed (none signed, 2 unsigned "
                               "(allowed)); the index chain holds, head 2:")


def test_unsigned_records_fail_unless_allowed(
        record_db: RecordDb, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _filed(record_db, tmp_path)
    assert main(["results", "verify", *record_db.verify_args(out)]) == 2  # no key to check signatures with: said so
    assert "--public-key FILE" in capsys.readouterr().err


def test_a_changed_file_is_named(record_db: RecordDb, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _filed(record_db, tmp_path)
    (out / "U1/r1/accelMagData.csv").write_bytes(DATA.replace(b"3", b"4"))  # same length, other bytes
    assert _verify(record_db, out, capsys) == (1, ["unit U1 run r1: file: changed: U1/r1/accelMagData.csv (since "
                                                   "filing)"])


def test_a_removed_file_is_named(record_db: RecordDb, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _filed(record_db, tmp_path)
    (out / "U2/r2/calibration.json").unlink()
    assert _verify(record_db, out, capsys) == (1, ["unit U2 run r2: missing: U2/r2/calibration.json is missing "
                                                   "(index row 2 names it)"])


def test_added_files_are_named_also_in_units_the_index_does_not_know(
        record_db: RecordDb, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _filed(record_db, tmp_path)
    (out / "U1/r1/extra.csv").write_bytes(b"x")
    (out / "U9/r9").mkdir(parents=True)
    (out / "U9/r9/calibration.json").write_bytes(b"{}")
    code, lines = _verify(record_db, out, capsys)
    assert (code, lines) == (1, ["unit U1 run r1: file: added: U1/r1/extra.csv (since filing)",
                                 "unit U9 run r9: unindexed: U9/r9 has no index row (the row was deleted, or the "
                                 "folder was never filed)"])


def test_storing_a_run_again_does_not_bless_an_edited_file(record_db: RecordDb, tmp_path: Path) -> None:
    out = _filed(record_db, tmp_path)
    (out / "U2/r2/accelMagData.csv").write_bytes(b"forged")
    store = record_db.store(out)
    store.store(_record(unit_serial="U2", run_id="r2"), {"accelMagData.csv": b"forged"})
    assert store.verify().problems == [FileProblem("changed", "U2/r2/accelMagData.csv")]
    store.close()


def test_plots_drawn_after_filing_are_filed_too(record_db: RecordDb, tmp_path: Path) -> None:
    from services.results.store import draw_plots
    from tests.services.results.units import store_request

    store = record_db.store(tmp_path)
    req = store_request("U7")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()}, plots_pending=True)
    assert draw_plots(unit, 9.81, 50.0, store.place) == 6  # five plots and the unit's report.html
    report = store.verify()
    assert report.problems == [] and report.files == len(req.files) + 1 + 6
    (unit / "accel.png").write_bytes(b"not the plot")
    assert store.verify().problems == [FileProblem("changed", "U7/" + req.record.run_id + "/accel.png")]
    store.close()
