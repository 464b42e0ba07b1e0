"""The results index's rows, chained by hash, and its format version.

Each filed unit is one row of ``calibrations`` (``index.sqlite``): its serial, run, station, line, verdict,
end, folder and filing time, and ``digests``: the sha256 of every file filed with it (``calibration.json``
and the datasets; canonical JSON, name -> hex digest). Rows are numbered (``seq``) and chained the way the
audit trail's are (``shared.chain``): ``hash`` is the SHA-256 of the previous row's ``hash`` followed by the
row's canonical JSON (every column but ``hash``), so a row deleted, reordered or edited breaks the chain at
that row, and a record file edited together with its digest breaks it too. Triggers refuse UPDATE and
DELETE: the results service only appends. Plots drawn later keep their digests in ``files`` (with the
others), outside the chain.

The index's format is SQLite's ``user_version``: 0 (before the rows were chained; nothing set) or 1. A
results service (the one writer) migrates an index of format 0 when it starts, as does ``linecal results
migrate``: its rows are chained in the order they were filed, each with the digests ``files`` kept for it (a
row filed before digests were kept gets none and stays ``unrecorded``). The chain vouches for the rows from
the migration on, not for what was done to them before it. An index of a later format is refused (a newer
linecal wrote it). Look-ups read format 0 as it is; ``verify`` needs format 1.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict, dataclass, replace
from typing import Any

from shared.chain import GENESIS, Link, canonical_json, chain_hash
from shared.errors import DataError

#: The chained rows' format (SQLite ``user_version``).
INDEX_VERSION = 1
#: The format before the rows were chained.
UNCHAINED = 0

_TABLE = """CREATE TABLE IF NOT EXISTS calibrations (
    seq INTEGER PRIMARY KEY, unit_serial TEXT NOT NULL, run_id TEXT NOT NULL, station TEXT NOT NULL,
    line TEXT NOT NULL, verdict TEXT NOT NULL, ended_at TEXT NOT NULL, path TEXT NOT NULL, stored_at TEXT NOT NULL,
    digests TEXT NOT NULL, prev TEXT NOT NULL, hash TEXT NOT NULL, UNIQUE (unit_serial, run_id))"""
_TRIGGERS = (
    """CREATE TRIGGER IF NOT EXISTS calibrations_append_only_update BEFORE UPDATE ON calibrations
        BEGIN SELECT RAISE(ABORT, 'the results index is append-only: rows are never changed'); END""",
    """CREATE TRIGGER IF NOT EXISTS calibrations_append_only_delete BEFORE DELETE ON calibrations
        BEGIN SELECT RAISE(ABORT, 'the results index is append-only: rows are never removed'); END""",
)
FILES_TABLE = """CREATE TABLE IF NOT EXISTS files (
    unit_serial TEXT NOT NULL, run_id TEXT NOT NULL, name TEXT NOT NULL, sha256 TEXT NOT NULL,
    PRIMARY KEY (unit_serial, run_id, name))"""
_COLUMNS = "seq, unit_serial, run_id, station, line, verdict, ended_at, path, stored_at, digests, prev, hash"


@dataclass(frozen=True)
class Filing:
    """What a unit's row says of it, before it is numbered and chained."""

    unit_serial: str
    run_id: str
    station: str
    line: str
    verdict: str
    ended_at: str
    #: The unit's folder, relative to the results directory.
    path: str
    stored_at: str


@dataclass(frozen=True)
class ChainedRow:
    seq: int
    unit_serial: str
    run_id: str
    station: str
    line: str
    verdict: str
    ended_at: str
    path: str
    stored_at: str
    #: Canonical JSON of name -> sha256 of the files filed with the row (kept as text: what is hashed).
    digests: str
    prev: str
    hash: str

    def body(self) -> dict[str, Any]:
        out = asdict(self)
        del out["hash"]
        return out

    def link(self) -> Link:
        return Link(self.seq, self.prev, self.hash, self.body())

    def filed(self) -> dict[str, str] | None:
        """The digests filed with the row; None when its text is not what linecal writes (edited)."""
        try:
            found = json.loads(self.digests)
        except json.JSONDecodeError:
            return None
        if not isinstance(found, dict) or not all(isinstance(v, str) for v in found.values()):
            return None
        return found


def chained(filing: Filing, digests: dict[str, str], seq: int, prev: str) -> ChainedRow:
    """The row ``seq`` of ``filing``, chained to the row whose hash is ``prev`` (every back-end chains so)."""
    partial = ChainedRow(seq=seq, **asdict(filing), digests=canonical_json(digests), prev=prev, hash="")
    return replace(partial, hash=chain_hash(prev, partial.body()))


def _version(db: sqlite3.Connection) -> int:
    return int(db.execute("PRAGMA user_version").fetchone()[0])


def _has_table(db: sqlite3.Connection, name: str) -> bool:
    return db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (name,)).fetchone() is not None


def open_index(db: sqlite3.Connection, where: str, migrate: bool) -> int:
    """Make a new index, or check an existing one's format; ``migrate``: chain an index of format 0 now (only
    the store's one writer may). Returns the format the index is in."""
    version = _version(db)
    if version > INDEX_VERSION:
        raise DataError(f"the index {where} is format {version}, newer than this linecal reads (up to "
                        f"{INDEX_VERSION}); upgrade linecal to use this results directory")
    if not _has_table(db, "calibrations"):
        db.execute("BEGIN IMMEDIATE")
        try:
            for statement in (_TABLE, *_TRIGGERS, FILES_TABLE, f"PRAGMA user_version = {INDEX_VERSION}"):
                db.execute(statement)
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        return INDEX_VERSION
    if version == UNCHAINED and migrate:
        _migrate_unchained(db)
        return INDEX_VERSION
    if version == UNCHAINED:
        return UNCHAINED
    for statement in (*_TRIGGERS, FILES_TABLE):
        db.execute(statement)
    db.commit()
    return version


def _migrate_unchained(db: sqlite3.Connection) -> None:
    """Format 0 -> 1 in one transaction: the rows chained in their filing order, with the digests kept for each."""
    db.execute("BEGIN IMMEDIATE")
    try:
        db.execute(FILES_TABLE)
        old = db.execute("SELECT unit_serial, run_id, station, line, verdict, ended_at, path, stored_at "
                         "FROM calibrations ORDER BY stored_at, unit_serial, run_id").fetchall()
        kept: dict[tuple[str, str], dict[str, str]] = {}
        for serial, run_id, name, digest in db.execute("SELECT unit_serial, run_id, name, sha256 FROM files"):
            kept.setdefault((serial, run_id), {})[name] = digest
        db.execute("ALTER TABLE calibrations RENAME TO calibrations_unchained")
        for statement in (_TABLE, *_TRIGGERS):
            db.execute(statement)
        for filed in old:
            filing = Filing(*filed)
            _append(db, filing, kept.get((filing.unit_serial, filing.run_id), {}))
        db.execute("DROP TABLE calibrations_unchained")
        db.execute(f"PRAGMA user_version = {INDEX_VERSION}")
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise


def _append(db: sqlite3.Connection, filing: Filing, digests: dict[str, str]) -> ChainedRow:
    last = db.execute("SELECT seq, hash FROM calibrations ORDER BY seq DESC LIMIT 1").fetchone()
    seq, prev = (last[0] + 1, last[1]) if last is not None else (1, GENESIS)
    row = chained(filing, digests, seq, prev)
    db.execute(f"INSERT INTO calibrations ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
               tuple(asdict(row).values()))
    return row


def append_row(db: sqlite3.Connection, filing: Filing, digests: dict[str, str]) -> ChainedRow | None:
    """Add the unit's row, chained to the last one, with its files' digests, in one transaction (read the last
    row, write the next); None (nothing written but digests not kept yet) when the unit has a row already: a
    row, once filed, is what was filed."""
    db.execute("BEGIN IMMEDIATE")
    try:
        have = db.execute("SELECT 1 FROM calibrations WHERE unit_serial = ? AND run_id = ?",
                          (filing.unit_serial, filing.run_id)).fetchone()
        row = None if have is not None else _append(db, filing, digests)
        insert_digests(db, filing.unit_serial, filing.run_id, digests)
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise
    return row


def insert_digests(db: sqlite3.Connection, serial: str, run_id: str, digests: dict[str, str]) -> None:
    # OR IGNORE: a digest, once kept, is what was filed; storing the run again must not bless edited files
    db.executemany("INSERT OR IGNORE INTO files VALUES (?, ?, ?, ?)",
                   [(serial, run_id, name, digest) for name, digest in sorted(digests.items())])


def chained_rows(db: sqlite3.Connection) -> list[ChainedRow]:
    return [ChainedRow(*r) for r in db.execute(f"SELECT {_COLUMNS} FROM calibrations ORDER BY seq")]


def kept_digests(db: sqlite3.Connection) -> dict[tuple[str, str], dict[str, str]]:
    """Every digest of ``files`` (the plots' too), by unit serial and run."""
    kept: dict[tuple[str, str], dict[str, str]] = {}
    for serial, run_id, name, digest in db.execute("SELECT unit_serial, run_id, name, sha256 FROM files"):
        kept.setdefault((serial, run_id), {})[name] = digest
    return kept
