"""The record database a results test runs on: ``sqlite`` (the files in the results directory) or ``postgresql``
(a database of its own on the session's PostgreSQL cluster, ``tests.postgres``). Tests take the ``record_db``
fixture and make their stores, services and trails through it, so each runs on both back-ends."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import psycopg

from services.results.audit import AUDIT_FILE, AuditTrail
from services.results.service import ResultsConfig
from services.results.store import INDEX_FILE, ResultStore

#: What a statement refused by either database raises.
RAW_ERRORS: tuple[type[Exception], ...] = (sqlite3.DatabaseError, psycopg.Error)
#: The line the tests' stores file for (the results service's `line`).
LINE = "l"
#: What each table's rows are scoped by in the plant database (one line's chain), and the triggers to drop there.
_SCOPE = {"calibrations": "store", "files": "store", "audit": "trail"}
_PG_TRIGGERS = {"calibrations": ("calibrations_append_only",), "audit": ("audit_append_only",)}
_SQLITE_TRIGGERS = {"calibrations": ("calibrations_append_only_update", "calibrations_append_only_delete"),
                    "audit": ("audit_append_only_update", "audit_append_only_delete")}


class Execute(Protocol):
    def __call__(self, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]: ...


@dataclass(frozen=True)
class RecordDb:
    name: str
    #: The database's URL (None: SQLite).
    url: str | None

    @property
    def postgres(self) -> bool:
        return self.url is not None

    def store(self, out: Path, create: bool = True, migrate: bool | None = None, line: str = LINE) -> ResultStore:
        return ResultStore(out, create, migrate, database=self.url, line=line)

    def config(self, **fields: Any) -> ResultsConfig:
        return ResultsConfig(**{"database": self.url, **fields})

    def trail(self, path: Path, create: bool = True, trail: str = "line") -> AuditTrail:
        return AuditTrail(path, create, database=self.url, trail=trail)

    def where_args(self, out: Path) -> list[str]:
        """The options of a look-up (``linecal results list``, ``history`` ...) that read what ``out``'s store filed."""
        return ["--out", str(out)] if self.url is None else ["--database", self.url]

    def verify_args(self, out: Path, line: str = LINE) -> list[str]:
        """``linecal results verify``'s options for the rows ``line``'s store filed into ``out``."""
        return ["--out", str(out)] + ([] if self.url is None else ["--database", self.url, "--line", line])

    @contextmanager
    def raw(self, out_or_file: Path, table: str, scope: str = LINE) -> Iterator[Execute]:
        """Statements on ``table`` behind linecal's back, as someone with write access to the database would:
        ``?`` placeholders; a ``WHERE`` of the line's own rows is added on PostgreSQL (``{scope}`` in the
        statement stands for it: ``WHERE {scope}`` or ``AND {scope}``)."""
        if self.url is None:
            path = out_or_file if out_or_file.suffix == ".sqlite" else out_or_file / INDEX_FILE
            db = sqlite3.connect(path)
            try:
                def run(sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
                    return db.execute(sql.replace("{scope}", "1 = 1"), args).fetchall()
                yield run
                db.commit()
            finally:
                db.close()
            return
        with psycopg.connect(self.url, autocommit=True) as conn:
            def run_pg(sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
                text = sql.replace("?", "%s").replace("{scope}", f"{_SCOPE[table]} = %s")
                cur = conn.execute(text.encode(), (*args, scope) if "{scope}" in sql else args)
                return cur.fetchall() if cur.description is not None else []
            yield run_pg

    def drop_triggers(self, out_or_file: Path, table: str) -> None:
        """Take away the table's append-only triggers, as someone who owns the file or the database can."""
        with self.raw(out_or_file, table) as run:
            if self.url is None:
                for trigger in _SQLITE_TRIGGERS[table]:
                    run(f"DROP TRIGGER IF EXISTS {trigger}")
            else:
                for trigger in _PG_TRIGGERS[table]:
                    run(f"ALTER TABLE {table} DISABLE TRIGGER {trigger}")

    def audit_path(self, folder: Path) -> Path:
        return folder / AUDIT_FILE

    def format(self, out: Path) -> int:
        """The index's format: SQLite's ``user_version``, or the plant database's schema version."""
        if self.url is None:
            with self.raw(out, "calibrations") as run:
                return int(run("PRAGMA user_version")[0][0])
        with psycopg.connect(self.url, autocommit=True) as conn:
            found = conn.execute("SELECT max(version) FROM linecal_schema").fetchone()
        return int(found[0]) if found is not None else 0

    def set_format(self, out: Path, version: int) -> str:
        """Mark the index as a later linecal's; what the refusal names it by."""
        if self.url is None:
            with self.raw(out, "calibrations") as run:
                run(f"PRAGMA user_version = {version}")
            return f"format {version}"
        with psycopg.connect(self.url, autocommit=True) as conn:
            conn.execute("INSERT INTO linecal_schema (version, name) VALUES (%s, 'a later one')", (version,))
        return f"schema version {version}"
