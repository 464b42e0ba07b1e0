"""The embedded back-end: the results index in ``index.sqlite`` of the results directory (one line's records,
``services.results.index`` keeps its format and its migration), the audit trail in ``audit.sqlite``
(``services.results.sqlite_audit``)."""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from services.results.database import AuditDatabase, DatabaseError, IndexRow, this_host
from services.results.index import (
    ChainedRow,
    Filing,
    append_row,
    chained_rows,
    insert_digests,
    kept_digests,
    open_index,
)
from shared.errors import DataError

INDEX_FILE = "index.sqlite"


def _failed(exc: sqlite3.Error) -> DatabaseError:
    """A write refused by SQLite: transient for a full disk ("database or disk is full"), else fatal."""
    if "full" in str(exc):
        return DatabaseError(f"{exc}; free space on the results disk; the record is sent again", transient=True)
    return DatabaseError(f"{exc}; make the results directory writable by the service's user (or give another "
                         "`out`) and start the service again", transient=False)


class SqliteIndex:
    def __init__(self, out: Path, writer: bool, migrate: bool) -> None:
        self.out = out.resolve()
        self.path = self.out / INDEX_FILE
        self.where = str(self.path)
        self._host = this_host()
        if not writer and not self.path.is_file():
            what = "does not exist" if not out.exists() else f"holds no {INDEX_FILE}"
            raise DataError(f"{out} is not a results directory: it {what}. Give the results service's `out` "
                            "directory (deploy/results.toml), e.g. --out /var/lib/linecal/results")
        try:
            # autocommit: every write is one explicit transaction (services.results.index)
            self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0, isolation_level=None)
            self.version = open_index(self._db, self.where, migrate)
        except sqlite3.Error as exc:
            raise DataError(f"cannot open the index {self.path}: {exc}; the results directory must be writable by "
                            "the service's user and the index a linecal index") from exc

    def connect(self) -> None:
        """Opened already: the file is this process's."""

    def file(self, filing: Filing, digests: dict[str, str]) -> ChainedRow | None:
        try:
            return append_row(self._db, filing, digests)
        except sqlite3.Error as exc:
            raise _failed(exc) from exc

    def add_digests(self, serial: str, run_id: str, digests: dict[str, str]) -> None:
        try:
            with self._db:
                self._db.execute("BEGIN")
                insert_digests(self._db, serial, run_id, digests)
        except sqlite3.Error as exc:
            raise _failed(exc) from exc

    def snapshot(self) -> tuple[list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
        try:
            self._db.execute("BEGIN")  # one read transaction: rows and digests of the same moment
            try:
                return chained_rows(self._db), kept_digests(self._db)
            finally:
                self._db.execute("COMMIT")
        except sqlite3.Error as exc:
            raise DatabaseError(f"cannot read the index {self.path}: {exc}", transient=False) from exc

    def rows(self, serial: str | None) -> list[IndexRow]:
        q = "SELECT unit_serial, run_id, station, line, verdict, ended_at, path FROM calibrations"
        args: tuple[str, ...] = ()
        if serial is not None:
            q += " WHERE unit_serial = ?"
            args = (serial,)
        try:
            found = self._db.execute(q + " ORDER BY ended_at, unit_serial", args).fetchall()
        except sqlite3.Error as exc:
            raise DatabaseError(f"cannot read the index {self.path}: {exc}", transient=False) from exc
        return [replace(IndexRow(*r), out=str(self.out), host=self._host) for r in found]

    def passed(self, serials: Sequence[str]) -> set[str]:
        marks = ", ".join("?" * len(serials))
        try:
            found = self._db.execute(f"SELECT DISTINCT unit_serial FROM calibrations WHERE verdict = 'PASS' AND "
                                     f"unit_serial IN ({marks})", list(serials)).fetchall()
        except sqlite3.Error as exc:
            raise DatabaseError(f"cannot read the index {self.path}: {exc}", transient=False) from exc
        return {r[0] for r in found}

    def close(self) -> None:
        self._db.close()


class SqliteBackend:
    def open_index(self, out: Path | None, line: str | None, writer: bool, migrate: bool) -> SqliteIndex:
        if out is None:
            raise DataError("say which results directory to read: --out DIR (its index.sqlite), or the `database` "
                            "the results services file into")
        return SqliteIndex(out, writer, migrate)

    def open_audit(self, path: Path, trail: str, create: bool) -> AuditDatabase:
        from services.results.sqlite_audit import SqliteAudit

        return SqliteAudit(path, create)
