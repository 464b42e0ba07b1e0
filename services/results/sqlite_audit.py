"""The embedded audit trail: one SQLite file (``audit.sqlite`` beside the results index by default), mode 0600.

Each append reads the last row and writes the next in one immediate transaction, so several processes (the
console, ``linecal console user``) may append at once. Opening the file puts its triggers back, should someone
have dropped them.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from collections.abc import Callable
from dataclasses import astuple
from pathlib import Path

from services.results.audit_rows import AuditEntry, AuditQuery
from shared.chain import GENESIS
from shared.errors import DataError

_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS audit (
        seq INTEGER PRIMARY KEY, at TEXT NOT NULL, user TEXT NOT NULL, role TEXT NOT NULL, source TEXT NOT NULL,
        action TEXT NOT NULL, target TEXT NOT NULL, outcome TEXT NOT NULL, detail TEXT NOT NULL,
        prev TEXT NOT NULL, hash TEXT NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS audit_at ON audit (at)",
    "CREATE INDEX IF NOT EXISTS audit_user ON audit (user)",
    """CREATE TRIGGER IF NOT EXISTS audit_append_only_update BEFORE UPDATE ON audit
        BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only: rows are never changed'); END""",
    """CREATE TRIGGER IF NOT EXISTS audit_append_only_delete BEFORE DELETE ON audit
        BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only: rows are never removed'); END""",
)
_COLUMNS = '"seq", at, "user", role, source, action, target, outcome, detail, prev, hash'


class SqliteAudit:
    def __init__(self, path: Path, create: bool) -> None:
        self.path = path
        self.where = str(path)
        if not path.parent.is_dir():
            raise DataError(f"the audit trail's folder {path.parent} does not exist: it is kept beside the results "
                            "index; start the results service first (it makes its directory), or set `audit_file` "
                            "in the console's file to a file in an existing folder")
        if not path.exists():
            if not create:
                raise DataError(f"{path} does not exist: no audit trail was written there yet; give the results "
                                "directory the console writes its trail into (`audit_file` of console.toml)")
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            except FileExistsError:
                pass  # another process made it first
            except OSError as exc:
                raise DataError(f"cannot create the audit trail {path}: {exc.strerror}; the folder must be writable "
                                "by the console's user") from exc
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(path, timeout=30.0, isolation_level=None, check_same_thread=False)
            for statement in _SCHEMA:
                self._db.execute(statement)
        except sqlite3.Error as exc:
            raise DataError(f"cannot open the audit trail {path}: {exc}; it must be a linecal audit file, "
                            "writable by the console's user") from exc

    def append(self, make: Callable[[int, str], AuditEntry]) -> AuditEntry:
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    last = self._db.execute("SELECT seq, hash FROM audit ORDER BY seq DESC LIMIT 1").fetchone()
                    entry = make(*((last[0] + 1, last[1]) if last is not None else (1, GENESIS)))
                    self._db.execute(f"INSERT INTO audit ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                     astuple(entry))
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise DataError(f"cannot write to the audit trail {self.path}: {exc}; the file must be writable by "
                                "the console's user and its disk not full") from exc
        return entry

    def _read(self, query: str, args: tuple[object, ...] | list[object]) -> list[AuditEntry]:
        with self._lock:
            try:
                return [AuditEntry(*r) for r in self._db.execute(query, args).fetchall()]
            except sqlite3.Error as exc:
                raise DataError(f"cannot read the audit trail {self.path}: {exc}") from exc

    def select(self, query: AuditQuery) -> list[AuditEntry]:
        sql, args = query.sql(_COLUMNS, "?")
        return self._read(sql, args)

    def row(self, seq: int) -> AuditEntry | None:
        found = self._read(f"SELECT {_COLUMNS} FROM audit WHERE seq = ?", (seq,))
        return found[0] if found else None

    def ordered(self) -> list[AuditEntry]:
        return self._read(f"SELECT {_COLUMNS} FROM audit ORDER BY seq", ())

    def close(self) -> None:
        with self._lock:
            self._db.close()
