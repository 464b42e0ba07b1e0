"""The record database behind the results index and the audit trail: what every back-end does (one interface),
and which back-end a ``database`` URL names.

* No ``database`` (the default): SQLite, embedded. ``index.sqlite`` in the results directory holds one line's
  results index, ``audit.sqlite`` beside it the console's audit trail (``services.results.sqlite_index``,
  ``services.results.sqlite_audit``).
* ``database = "postgresql://USER@HOST:PORT/DBNAME"``: one PostgreSQL database for the plant, shared by the
  results services and consoles of several lines (``services.results.postgres``). Each line's index rows and
  audit rows are chains of their own; the line's store says where its files are (host and results
  directory); look-ups see every line.

``services.results.backends`` picks the back-end a setting names. Either way the rows are the same
(``ChainedRow``, ``AuditEntry``), chained the same way, and the files (records, datasets, plots) stay on each
line's disk. A back-end translates its driver's errors into ``DatabaseError`` at its boundary, saying whether
the failure may pass by itself (``transient``: a full disk, a database that does not answer) or needs someone
to fix something.
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from shared.errors import LinecalError

if TYPE_CHECKING:
    from services.results.audit_rows import AuditEntry, AuditQuery
    from services.results.index import ChainedRow, Filing

#: URL schemes of the plant database (anything else is refused when the file is read).
POSTGRES_SCHEMES = ("postgresql", "postgres")


class DatabaseError(LinecalError):
    """The record database failed. ``transient``: it may pass without anyone touching the service (a full disk,
    a database server restarting or unreachable): what was being filed waits and is sent again."""

    def __init__(self, message: str, transient: bool) -> None:
        super().__init__(message, transient)  # both in args: the error crosses the plot workers' pipes whole
        self.transient = transient

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class IndexRow:
    unit_serial: str
    run_id: str
    station: str
    line: str
    verdict: str
    ended_at: str
    #: The unit's folder, relative to ``out``.
    path: str
    #: The results directory the folder is in, and the host that directory is on.
    out: str = ""
    host: str = ""


class IndexDatabase(Protocol):
    """The results index of one results directory (a writer), or of every line the database holds (a reader)."""

    #: What messages name: the index file, or the database's URL without its password.
    where: str
    #: The format its rows are in (``services.results.index``).
    version: int

    def connect(self) -> None:
        """Reach the index now (a writer at start): a database that is not there or refuses says so at once."""
        ...

    def file(self, filing: Filing, digests: dict[str, str]) -> ChainedRow | None:
        """The unit's row, chained to the last one, and its digests, in one transaction; None (the digests kept,
        nothing else written) when the unit's run has a row already."""
        ...

    def add_digests(self, serial: str, run_id: str, digests: dict[str, str]) -> None:
        """Keep digests of files filed later (the plots); one already kept stays as it was."""
        ...

    def snapshot(self) -> tuple[list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
        """The chained rows in order and every kept digest, read in one transaction."""
        ...

    def rows(self, serial: str | None) -> list[IndexRow]:
        """The rows (of one unit), by ``ended_at`` then serial as text."""
        ...

    def passed(self, serials: Sequence[str]) -> set[str]:
        """Which of ``serials`` have a PASS on file: one query."""
        ...

    def close(self) -> None: ...


class AuditDatabase(Protocol):
    """One audit trail's rows."""

    where: str

    def append(self, make: Callable[[int, str], AuditEntry]) -> AuditEntry:
        """Add the row ``make(seq, prev)`` builds from the next number and the last row's hash, reading the last
        row and writing the next in one transaction that no other writer of the trail interleaves."""
        ...

    def select(self, query: AuditQuery) -> list[AuditEntry]: ...

    def row(self, seq: int) -> AuditEntry | None: ...

    def ordered(self) -> list[AuditEntry]:
        """Every row, by ``seq``."""
        ...

    def close(self) -> None: ...


class Backend(Protocol):
    def open_index(self, out: Path | None, line: str | None, writer: bool, migrate: bool) -> IndexDatabase:
        """``out``: the results directory (a reader of a plant database needs none); ``line``: the line whose rows
        are read and written (None: every line, reading only); ``writer``: it files (it may create what is
        missing); ``migrate``: bring the schema to this linecal's (only a writer may)."""
        ...

    def open_audit(self, path: Path, trail: str, create: bool) -> AuditDatabase:
        """``path``: the SQLite file of the embedded trail; ``trail``: the line whose trail it is."""
        ...


def redacted(url: str) -> str:
    """A database URL as messages name it: without its password (neither in the address nor as a parameter)."""
    parts = urlsplit(url)
    netloc = parts.netloc
    if "@" in netloc:
        login, _, hostport = netloc.rpartition("@")
        netloc = f"{login.split(':', 1)[0]}@{hostport}"
    query = urlencode([(k, v) for k, v in parse_qsl(parts.query) if k.lower() != "password"])
    return urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))


def check_url(url: str) -> str:
    """A ``database`` setting as given, or ``ValueError`` saying what is expected (in a configuration model)."""
    parts = urlsplit(url)
    if parts.scheme not in POSTGRES_SCHEMES or not parts.path.strip("/"):
        raise ValueError(f"{redacted(url)!r} is not a database linecal keeps records in; expected "
                         "postgresql://USER@HOST:PORT/DBNAME (the password from ~/.pgpass or PGPASSWORD, or in the "
                         "URL), or leave `database` out for the SQLite index in the results directory")
    return url


def this_host() -> str:
    """The name the database records a results directory's host under."""
    return socket.gethostname()
