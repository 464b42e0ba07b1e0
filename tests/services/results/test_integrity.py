"""``linecal results verify`` on records the real line filed: the solver fitted simulated units and signed
their records with the key ``linecal deploy certs`` made, the results service filed them over a real bus.
Every tampering below edits those files (a copy per test) the way someone with the results disk could."""

from __future__ import annotations

import json
import shutil
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import pytest

from linecal.cli import main
from linecal.inprocess import InProcessLine
from services.results.index import chained_rows
from services.results.store import INDEX_FILE
from services.solver.config import SolverConfig
from shared.chain import chain_hash
from shared.records import load_record
from shared.security import make_line_security
from shared.signing import key_id, load_public_key
from tests.conftest import SharedFits, free_endpoint
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import acked

_DROP_TRIGGERS = ("DROP TRIGGER calibrations_append_only_update; DROP TRIGGER calibrations_append_only_delete;")


@dataclass(frozen=True)
class Filed:
    out: Path  # the results directory the line filed into (copied by each test before it edits it)
    public_key: Path
    serials: list[str]


def _run_line(out: Path, shared_fits: SharedFits, key: Path | None, slots: int) -> list[str]:
    line = InProcessLine(out, line="verify", plots=False, endpoint=free_endpoint(), fitter_for=shared_fits.batch,
                         solver=SolverConfig(grace_s=3.0, signing_key_file=key))
    try:
        line.add_station("g1", slots=slots, time_scale=TIME_SCALE, seed=41)
        assert line.run_all(close_after=True)["g1"].completed
        acked(line, slots)
    finally:
        line.close()
    return sorted(p.parent.parent.name for p in out.glob("*/*/calibration.json"))


@pytest.fixture(scope="module")
def filed(tmp_path_factory: pytest.TempPathFactory, shared_fits: SharedFits) -> Filed:
    base = tmp_path_factory.mktemp("signed")
    secure = make_line_security("verify", ["g1"], base / "secure", router_host="localhost")
    serials = _run_line(base / "results", shared_fits, secure.record_key, slots=3)
    assert len(serials) == 3
    return Filed(base / "results", secure.record_public_key, serials)


def _copy(filed: Filed, tmp_path: Path) -> Path:
    out = tmp_path / "results"
    shutil.copytree(filed.out, out)
    return out


def _verify(out: Path, key: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, list[str]]:
    code = main(["results", "verify", "--out", str(out), "--public-key", str(key), *extra])
    return code, capsys.readouterr().out.splitlines()


def _rows(out: Path) -> list[tuple[int, str, str]]:
    db = sqlite3.connect(out / INDEX_FILE)
    try:
        return [(r.seq, r.unit_serial, r.run_id) for r in chained_rows(db)]
    finally:
        db.close()


def _seq(out: Path, serial: str) -> int:
    return next(seq for seq, s, _ in _rows(out) if s == serial)


def _record_path(out: Path, serial: str) -> Path:
    (path,) = out.glob(f"{serial}/*/calibration.json")
    return path


def _edit_gain(path: Path) -> bytes:
    """The accelerometer's first gain changed by 0.1 % in the record file (written as the service writes it)."""
    doc = json.loads(path.read_text())
    gain = doc["accel"]["gain"]
    if isinstance(gain[0], list):
        gain[0][0] *= 1.001
    else:
        gain[0] *= 1.001
    data = json.dumps(doc, indent=2).encode()
    path.write_bytes(data)
    return data


def test_the_lines_records_are_signed_and_verify(filed: Filed, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    kid = key_id(load_public_key(filed.public_key))
    for serial in filed.serials:
        record = load_record(_record_path(filed.out, serial).read_text())
        assert record.format_version == 6 and record.signature is not None and record.signature.key_id == kid
    code, lines = _verify(filed.out, filed.public_key, capsys)
    assert code == 0, lines
    assert lines[0].startswith(f"all 3 record(s) in {filed.out} are as filed (3 signed by key {kid}); the index "
                               "chain holds, head 3:")
    # the results service's own file names the directory and the key
    toml = tmp_path / "results.toml"
    toml.write_text(f'out = "{filed.out}"\nrecord_public_key_file = "{filed.public_key}"\n')
    assert main(["results", "verify", "--config", str(toml)]) == 0
    assert capsys.readouterr().out.splitlines() == lines


def test_a_number_edited_in_a_record_file_is_caught(filed: Filed, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    path = _record_path(out, filed.serials[1])
    _edit_gain(path)
    run = path.parent.name
    code, lines = _verify(out, filed.public_key, capsys)
    assert code == 1
    who = f"unit {filed.serials[1]} run {run}"
    assert lines == [f"{who}: digest: {filed.serials[1]}/{run}/calibration.json changed since filing: its sha256 is "
                     f"not the one index row {_seq(out, filed.serials[1])} kept",
                     f"{who}: signature: the signature does not match the record: it was changed after the solver "
                     "signed it"]


def _forge_index(out: Path, serial: str, data: bytes, rechain: bool) -> None:
    """The index edited to bless the edited file: its digest in the row (and in ``files``), and with ``rechain``
    every hash from that row on made again, as a writer who knows the chain's rule would."""
    import hashlib

    digest = hashlib.sha256(data).hexdigest()
    db = sqlite3.connect(out / INDEX_FILE)
    with db:
        db.executescript(_DROP_TRIGGERS)
        db.execute("UPDATE files SET sha256 = ? WHERE unit_serial = ? AND name = 'calibration.json'", (digest, serial))
        rows = chained_rows(db)
        prev = None
        for row in rows:
            if row.unit_serial == serial:
                filed = row.filed()
                assert filed is not None
                filed["calibration.json"] = digest
                db.execute("UPDATE calibrations SET digests = ? WHERE seq = ?",
                           (json.dumps(filed, sort_keys=True, separators=(",", ":")), row.seq))
                prev = row.prev
            if rechain and prev is not None:
                (again,) = [r for r in chained_rows(db) if r.seq == row.seq]
                again_body = {**again.body(), "prev": prev}
                new_hash = chain_hash(prev, again_body)
                db.execute("UPDATE calibrations SET prev = ?, hash = ? WHERE seq = ?", (prev, new_hash, row.seq))
                prev = new_hash
    db.close()


def test_a_record_edited_with_its_index_row_is_caught(filed: Filed, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    serial = filed.serials[0]
    path = _record_path(out, serial)
    _forge_index(out, serial, _edit_gain(path), rechain=False)
    who = f"unit {serial} run {path.parent.name}"
    code, lines = _verify(out, filed.public_key, capsys)
    assert code == 1
    seq = _seq(out, serial)
    assert lines == [f"{who}: chain: chain break at row {seq}: row {seq} was changed after it was written: its hash "
                     "does not match",
                     f"{who}: signature: the signature does not match the record: it was changed after the solver "
                     "signed it"]


def test_a_record_edited_with_the_whole_chain_rewritten_fails_its_signature(
        filed: Filed, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    serial = filed.serials[0]
    path = _record_path(out, serial)
    _forge_index(out, serial, _edit_gain(path), rechain=True)
    code, lines = _verify(out, filed.public_key, capsys)
    assert code == 1  # digests and chain agree with the forgery now: only the solver's key could sign it
    assert lines == [f"unit {serial} run {path.parent.name}: signature: the signature does not match the record: it "
                     "was changed after the solver signed it"]


def test_a_deleted_index_row_is_caught(filed: Filed, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    rows = _rows(out)
    db = sqlite3.connect(out / INDEX_FILE)
    with db:
        db.executescript(_DROP_TRIGGERS)
        db.execute("DELETE FROM calibrations WHERE seq = 2")
    db.close()
    code, lines = _verify(out, filed.public_key, capsys)
    _, s2, r2 = rows[1]
    _, s3, r3 = rows[2]
    assert code == 1
    assert lines == [f"unit {s3} run {r3}: chain: chain break at row 3: row 2 is missing (the next row is 3)",
                     f"unit {s2} run {r2}: unindexed: {s2}/{r2} has no index row (the row was deleted, or the "
                     "folder was never filed)"]


def test_the_last_row_deleted_or_rows_reordered_are_caught(filed: Filed, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    rows = _rows(out)
    assert main(["results", "verify", "--out", str(out), "--public-key", str(filed.public_key)]) == 0
    head = capsys.readouterr().out.split("head ")[1].split(" ")[0]
    db = sqlite3.connect(out / INDEX_FILE)
    with db:
        db.executescript(_DROP_TRIGGERS)
        db.execute("DELETE FROM calibrations WHERE seq = 3")
        db.execute("UPDATE calibrations SET seq = 9 WHERE seq = 1")
        db.execute("UPDATE calibrations SET seq = 1 WHERE seq = 2")
        db.execute("UPDATE calibrations SET seq = 2 WHERE seq = 9")
    db.close()
    code, lines = _verify(out, filed.public_key, capsys, "--head", head)
    (_, s1, r1), (_, s2, r2), (_, s3, r3) = rows
    assert code == 1
    assert lines == [f"unit {s2} run {r2}: chain: chain break at row 1: row 1 does not start the chain: its prev is "
                     "not the 64 zeros a first row has",
                     f"unit {s1} run {r1}: chain: chain break at row 2: row 2 does not follow row 1: its prev is not "
                     "that row's hash",
                     "index: head: row 3 of the head kept is gone (rows were cut off); the index now ends at row 2",
                     f"unit {s3} run {r3}: unindexed: {s3}/{r3} has no index row (the row was deleted, or the "
                     "folder was never filed)"]


def test_a_missing_record_file_and_a_changed_dataset_are_named(filed: Filed, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(filed, tmp_path)
    path = _record_path(out, filed.serials[2])
    path.unlink()
    dataset = _record_path(out, filed.serials[0]).parent / "accelMagData.csv"
    dataset.write_text(dataset.read_text().replace("0", "1", 1))
    code, lines = _verify(out, filed.public_key, capsys)
    rel0 = dataset.parent.relative_to(out)
    rel2 = path.parent.relative_to(out)
    assert code == 1
    assert lines == [f"unit {filed.serials[2]} run {path.parent.name}: missing: {rel2}/calibration.json is missing "
                     f"(index row {_seq(out, filed.serials[2])} names it)",
                     f"unit {filed.serials[0]} run {dataset.parent.name}: file: changed: {rel0}/accelMagData.csv "
                     "(since filing)"]


def test_a_record_checked_against_another_lines_key_is_named(filed: Filed, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    other = make_line_security("other", ["g1"], tmp_path / "other", router_host="localhost")
    code, lines = _verify(filed.out, other.record_public_key, capsys)
    assert code == 1 and len(lines) == 3
    assert all(": signature: signed by another key ('sha256:" in line for line in lines)


def test_a_solver_without_a_key_files_unsigned_records_that_fail_unless_allowed(
        filed: Filed, tmp_path: Path, shared_fits: SharedFits, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "results"
    (serial,) = _run_line(out, shared_fits, None, slots=1)
    doc = json.loads(_record_path(out, serial).read_text())
    assert doc["format_version"] == 6 and doc["signature"] is None  # unsigned, and saying so
    code, lines = _verify(out, filed.public_key, capsys)
    assert code == 1
    assert lines == [f"unit {serial} run {_record_path(out, serial).parent.name}: unsigned: the record carries no "
                     "signature (its solver had no signing key, or it was filed before records were signed)"]
    code, lines = _verify(out, filed.public_key, capsys, "--allow-unsigned")
    assert code == 0 and "(0 signed by key" in lines[0] and "1 unsigned (allowed)" in lines[0]
