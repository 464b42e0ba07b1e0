"""Which back-end of ``services.results.database`` a ``database`` setting names, and a results directory's index
named so that another process (a plot worker) can open it again."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from services.results.database import Backend, check_url
from shared.errors import ConfigError


def backend(database: str | None) -> Backend:
    """The back-end a ``database`` setting names: None, SQLite files; a ``postgresql://`` URL, that database."""
    if database is None:
        from services.results.sqlite_backend import SqliteBackend

        return SqliteBackend()
    try:
        check_url(database)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    from services.results.postgres.backend import PostgresBackend  # psycopg: only where a plant database is used

    return PostgresBackend(database)


@dataclass(frozen=True)
class IndexPlace:
    """Where a results directory's index is: enough to open it again in another process (the plot workers,
    which keep the plots' digests)."""

    out: Path
    database: str | None
    line: str

    def add_digests(self, serial: str, run_id: str, digests: dict[str, str]) -> None:
        db = backend(self.database).open_index(self.out, self.line, writer=True, migrate=False)
        try:
            db.add_digests(serial, run_id, digests)
        finally:
            db.close()
