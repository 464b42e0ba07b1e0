"""``linecal results verify`` on records the real line filed: the solver fitted simulated units and signed
their records with the key ``linecal deploy certs`` made, the results service filed them over a real bus, into
either record database (the line runs once per back-end). Every tampering below edits those files and index rows
(a copy of both per test) the way someone with the results disk or write access to the database could."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from linecal.cli import main
from linecal.inprocess import InProcessLine
from services.results.index import ChainedRow
from services.solver.config import SolverConfig
from shared.chain import chain_hash
from shared.records import load_record
from shared.security import make_line_security
from shared.signing import key_id, load_public_key
from tests.conftest import SharedFits, free_endpoint
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import acked
from tests.postgres import Cluster
from tests.record_db import Execute, RecordDb

#: The line the tests' line files for: its rows of the database are the ones verified and tampered with.
LINE = "verify"
_ROW_COLUMNS = ", ".join(f.name for f in dataclasses.fields(ChainedRow))


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def record_db(request: pytest.FixtureRequest) -> RecordDb:
    """The back-end the module's line files into, made once per module (``tests.conftest``'s is made per test):
    on PostgreSQL a database of its own, which each test that tampers copies (``_copy``)."""
    if request.param == "sqlite":
        return RecordDb("sqlite", None)
    cluster: Cluster = request.getfixturevalue("postgres_cluster")
    url, drop = cluster.create_database()
    request.addfinalizer(drop)
    return RecordDb("postgresql", url)


def _new_db(record_db: RecordDb, request: pytest.FixtureRequest, template: RecordDb | None = None) -> RecordDb:
    """A record database of the test's own on ``record_db``'s back-end: on PostgreSQL a new one, empty or a copy
    of ``template``'s (dropped after the test); SQLite's index is in the results directory, copied with it."""
    if record_db.url is None:
        return record_db
    cluster: Cluster = request.getfixturevalue("postgres_cluster")
    source = "template0" if template is None or template.url is None else urlsplit(template.url).path.lstrip("/")
    url, drop = cluster.create_database(source)
    request.addfinalizer(drop)
    return RecordDb(record_db.name, url)


@dataclass(frozen=True)
class Filed:
    out: Path  # the results directory the line filed into (copied by each test before it edits it)
    db: RecordDb  # the record database it filed into (copied with it)
    public_key: Path
    serials: list[str]


@dataclass(frozen=True)
class Copy:
    """A test's own copy of what the line filed: the files and the index rows, free to tamper with."""
    out: Path
    db: RecordDb


def _run_line(out: Path, db: RecordDb, shared_fits: SharedFits, key: Path | None, slots: int) -> list[str]:
    line = InProcessLine(out, line=LINE, plots=False, endpoint=free_endpoint(), fitter_for=shared_fits.batch,
                         solver=SolverConfig(grace_s=3.0, signing_key_file=key), results_settings=db.config())
    try:
        line.add_station("g1", slots=slots, time_scale=TIME_SCALE, seed=41)
        assert line.run_all(close_after=True)["g1"].completed
        acked(line, slots)
    finally:
        line.close()
    return sorted(p.parent.parent.name for p in out.glob("*/*/calibration.json"))


@pytest.fixture(scope="module")
def filed(record_db: RecordDb, tmp_path_factory: pytest.TempPathFactory, shared_fits: SharedFits) -> Filed:
    base = tmp_path_factory.mktemp("signed")
    secure = make_line_security(LINE, ["g1"], base / "secure", router_host="localhost")
    serials = _run_line(base / "results", record_db, shared_fits, secure.record_key, slots=3)
    assert len(serials) == 3
    return Filed(base / "results", record_db, secure.record_public_key, serials)


def _copy(filed: Filed, tmp_path: Path, request: pytest.FixtureRequest) -> Copy:
    out = tmp_path / "results"
    shutil.copytree(filed.out, out)
    return Copy(out, _new_db(filed.db, request, template=filed.db))


def _verify(db: RecordDb, out: Path, key: Path, capsys: pytest.CaptureFixture[str],
            *extra: str) -> tuple[int, list[str]]:
    code = main(["results", "verify", *db.verify_args(out, LINE), "--public-key", str(key), *extra])
    return code, capsys.readouterr().out.splitlines()


def _chained(run: Execute) -> list[ChainedRow]:
    return [ChainedRow(*r) for r in run(f"SELECT {_ROW_COLUMNS} FROM calibrations WHERE {{scope}} ORDER BY seq")]


def _rows(copy: Copy) -> list[tuple[int, str, str]]:
    with copy.db.raw(copy.out, "calibrations", scope=LINE) as run:
        return [(r.seq, r.unit_serial, r.run_id) for r in _chained(run)]


def _seq(copy: Copy, serial: str) -> int:
    return next(seq for seq, s, _ in _rows(copy) if s == serial)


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
    code, lines = _verify(filed.db, filed.out, filed.public_key, capsys)
    assert code == 0, lines
    assert lines[0].startswith(f"all 3 record(s) in {filed.out} are as filed (3 signed by key {kid}); the index "
                               "chain holds, head 3:")
    # the results service's own file names the directory and the key (and the database and line, if any)
    toml = tmp_path / "results.toml"
    database = "" if filed.db.url is None else f'database = "{filed.db.url}"\nline = "{LINE}"\n'
    toml.write_text(f'out = "{filed.out}"\nrecord_public_key_file = "{filed.public_key}"\n{database}')
    assert main(["results", "verify", "--config", str(toml)]) == 0
    assert capsys.readouterr().out.splitlines() == lines


def test_a_number_edited_in_a_record_file_is_caught(filed: Filed, tmp_path: Path, request: pytest.FixtureRequest,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    path = _record_path(copy.out, filed.serials[1])
    _edit_gain(path)
    run = path.parent.name
    code, lines = _verify(copy.db, copy.out, filed.public_key, capsys)
    assert code == 1
    who = f"unit {filed.serials[1]} run {run}"
    assert lines == [f"{who}: digest: {filed.serials[1]}/{run}/calibration.json changed since filing: its sha256 is "
                     f"not the one index row {_seq(copy, filed.serials[1])} kept",
                     f"{who}: signature: the signature does not match the record: it was changed after the solver "
                     "signed it"]


def _forge_index(copy: Copy, serial: str, data: bytes, rechain: bool) -> None:
    """The index edited to bless the edited file: its digest in the row (and in ``files``), and with ``rechain``
    every hash from that row on made again, as a writer who knows the chain's rule would."""
    digest = hashlib.sha256(data).hexdigest()
    copy.db.drop_triggers(copy.out, "calibrations")
    with copy.db.raw(copy.out, "files", scope=LINE) as run:
        run("UPDATE files SET sha256 = ? WHERE unit_serial = ? AND name = 'calibration.json' AND {scope}",
            (digest, serial))
    with copy.db.raw(copy.out, "calibrations", scope=LINE) as run:
        rows = _chained(run)
        prev = None
        for row in rows:
            if row.unit_serial == serial:
                filed = row.filed()
                assert filed is not None
                filed["calibration.json"] = digest
                run("UPDATE calibrations SET digests = ? WHERE seq = ? AND {scope}",
                    (json.dumps(filed, sort_keys=True, separators=(",", ":")), row.seq))
                prev = row.prev
            if rechain and prev is not None:
                (again,) = [r for r in _chained(run) if r.seq == row.seq]
                again_body = {**again.body(), "prev": prev}
                new_hash = chain_hash(prev, again_body)
                run("UPDATE calibrations SET prev = ?, hash = ? WHERE seq = ? AND {scope}", (prev, new_hash, row.seq))
                prev = new_hash


def test_a_record_edited_with_its_index_row_is_caught(filed: Filed, tmp_path: Path, request: pytest.FixtureRequest,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    serial = filed.serials[0]
    path = _record_path(copy.out, serial)
    _forge_index(copy, serial, _edit_gain(path), rechain=False)
    who = f"unit {serial} run {path.parent.name}"
    code, lines = _verify(copy.db, copy.out, filed.public_key, capsys)
    assert code == 1
    seq = _seq(copy, serial)
    assert lines == [f"{who}: chain: chain break at row {seq}: row {seq} was changed after it was written: its hash "
                     "does not match",
                     f"{who}: signature: the signature does not match the record: it was changed after the solver "
                     "signed it"]


def test_a_record_edited_with_the_whole_chain_rewritten_fails_its_signature(
        filed: Filed, tmp_path: Path, request: pytest.FixtureRequest, capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    serial = filed.serials[0]
    path = _record_path(copy.out, serial)
    _forge_index(copy, serial, _edit_gain(path), rechain=True)
    code, lines = _verify(copy.db, copy.out, filed.public_key, capsys)
    assert code == 1  # digests and chain agree with the forgery now: only the solver's key could sign it
    assert lines == [f"unit {serial} run {path.parent.name}: signature: the signature does not match the record: it "
                     "was changed after the solver signed it"]


def test_a_deleted_index_row_is_caught(filed: Filed, tmp_path: Path, request: pytest.FixtureRequest,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    rows = _rows(copy)
    copy.db.drop_triggers(copy.out, "calibrations")
    with copy.db.raw(copy.out, "calibrations", scope=LINE) as run:
        run("DELETE FROM calibrations WHERE seq = 2 AND {scope}")
    code, lines = _verify(copy.db, copy.out, filed.public_key, capsys)
    _, s2, r2 = rows[1]
    _, s3, r3 = rows[2]
    assert code == 1
    assert lines == [f"unit {s3} run {r3}: chain: chain break at row 3: row 2 is missing (the next row is 3)",
                     f"unit {s2} run {r2}: unindexed: {s2}/{r2} has no index row (the row was deleted, or the "
                     "folder was never filed)"]


def test_the_last_row_deleted_or_rows_reordered_are_caught(filed: Filed, tmp_path: Path,
                                                           request: pytest.FixtureRequest,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    rows = _rows(copy)
    assert main(["results", "verify", *copy.db.verify_args(copy.out, LINE), "--public-key",
                 str(filed.public_key)]) == 0
    head = capsys.readouterr().out.split("head ")[1].split(" ")[0]
    copy.db.drop_triggers(copy.out, "calibrations")
    with copy.db.raw(copy.out, "calibrations", scope=LINE) as run:
        run("DELETE FROM calibrations WHERE seq = 3 AND {scope}")
        run("UPDATE calibrations SET seq = 9 WHERE seq = 1 AND {scope}")
        run("UPDATE calibrations SET seq = 1 WHERE seq = 2 AND {scope}")
        run("UPDATE calibrations SET seq = 2 WHERE seq = 9 AND {scope}")
    code, lines = _verify(copy.db, copy.out, filed.public_key, capsys, "--head", head)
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
                                                               request: pytest.FixtureRequest,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    copy = _copy(filed, tmp_path, request)
    out = copy.out
    path = _record_path(out, filed.serials[2])
    path.unlink()
    dataset = _record_path(out, filed.serials[0]).parent / "accelMagData.csv"
    dataset.write_text(dataset.read_text().replace("0", "1", 1))
    code, lines = _verify(copy.db, out, filed.public_key, capsys)
    rel0 = dataset.parent.relative_to(out)
    rel2 = path.parent.relative_to(out)
    assert code == 1
    assert lines == [f"unit {filed.serials[2]} run {path.parent.name}: missing: {rel2}/calibration.json is missing "
                     f"(index row {_seq(copy, filed.serials[2])} names it)",
                     f"unit {filed.serials[0]} run {dataset.parent.name}: file: changed: {rel0}/accelMagData.csv "
                     "(since filing)"]


def test_a_record_checked_against_another_lines_key_is_named(filed: Filed, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    other = make_line_security("other", ["g1"], tmp_path / "other", router_host="localhost")
    code, lines = _verify(filed.db, filed.out, other.record_public_key, capsys)
    assert code == 1 and len(lines) == 3
    assert all(": signature: signed by another key ('sha256:" in line for line in lines)


def test_a_solver_without_a_key_files_unsigned_records_that_fail_unless_allowed(
        filed: Filed, tmp_path: Path, shared_fits: SharedFits, request: pytest.FixtureRequest,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "results"
    db = _new_db(filed.db, request)
    (serial,) = _run_line(out, db, shared_fits, None, slots=1)
    doc = json.loads(_record_path(out, serial).read_text())
    assert doc["format_version"] == 6 and doc["signature"] is None  # unsigned, and saying so
    code, lines = _verify(db, out, filed.public_key, capsys)
    assert code == 1
    assert lines == [f"unit {serial} run {_record_path(out, serial).parent.name}: unsigned: the record carries no "
                     "signature (its solver had no signing key, or it was filed before records were signed)"]
    code, lines = _verify(db, out, filed.public_key, capsys, "--allow-unsigned")
    assert code == 0 and "(0 signed by key" in lines[0] and "1 unsigned (allowed)" in lines[0]
