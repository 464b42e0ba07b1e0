"""The plant database's schema, in versioned migrations: ``migrations/NNNN_name.sql`` in this package, applied in
order, each once, each in one transaction with the row of ``linecal_schema`` that says it was.

A writer (a results service, a console) migrates when it connects; several starting at once take turns (an
advisory lock held for the transaction), so each migration runs once. A reader (a look-up) never changes the
schema: a database that has none yet, or an older one, is named with what to do. A database a newer linecal
migrated further is refused by both: this one would not know its tables.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources

import psycopg

from services.results.database import DatabaseError

#: The advisory lock the migrations take turns under (an arbitrary number that is linecal's).
_LOCK_KEY = 0x6C696E6563616C
_NAME = re.compile(r"(\d{4})_([a-z0-9_]+)\.sql")
_VERSIONS = """CREATE TABLE IF NOT EXISTS linecal_schema (
    version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied_at TIMESTAMPTZ NOT NULL DEFAULT now())"""


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    sql: str


def migrations() -> list[Migration]:
    """The migrations this linecal ships, oldest first."""
    found = []
    for entry in resources.files(__package__).joinpath("migrations").iterdir():
        match = _NAME.fullmatch(entry.name)
        if match is not None:
            found.append(Migration(int(match[1]), match[2], entry.read_text(encoding="utf-8")))
    return sorted(found, key=lambda m: m.version)


#: The schema version this linecal reads and writes: its newest migration's.
SCHEMA_VERSION = migrations()[-1].version


def _applied(conn: psycopg.Connection) -> set[int]:
    if conn.execute("SELECT to_regclass('linecal_schema')").fetchone() == (None,):
        return set()
    return {v for (v,) in conn.execute("SELECT version FROM linecal_schema")}


def _refuse_newer(applied: set[int], where: str) -> None:
    newest = max(applied, default=0)
    if newest > SCHEMA_VERSION:
        raise DatabaseError(f"the record database {where} is at schema version {newest}, newer than this linecal "
                            f"knows (up to {SCHEMA_VERSION}); upgrade linecal on this machine to use it",
                            transient=False)


def migrate(conn: psycopg.Connection, where: str) -> list[int]:
    """Apply the migrations the database lacks, in order; the versions applied now."""
    done: list[int] = []
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
        conn.execute(_VERSIONS)
        applied = _applied(conn)
        _refuse_newer(applied, where)
        for m in migrations():
            if m.version not in applied:
                conn.execute(m.sql.encode())  # no parameters: several statements in one go
                conn.execute("INSERT INTO linecal_schema (version, name) VALUES (%s, %s)", (m.version, m.name))
                done.append(m.version)
    return done


def check(conn: psycopg.Connection, where: str) -> None:
    """Refuse a database a reader cannot use: without linecal's tables yet, at an older or a newer version."""
    applied = _applied(conn)
    _refuse_newer(applied, where)
    if max(applied, default=0) < SCHEMA_VERSION:
        what = "has no linecal tables yet" if not applied else f"is at schema version {max(applied)}"
        raise DatabaseError(f"the record database {where} {what} (this linecal reads version {SCHEMA_VERSION}); "
                            "start a results service with it (it migrates the schema when it starts) or run "
                            f"`linecal results migrate --database {where}`", transient=False)
