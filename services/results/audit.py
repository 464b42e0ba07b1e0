"""The audit trail: who did what on the line, when, from where, to what, and how it ended.

Kept in one SQLite file beside the results index (``<results dir>/audit.sqlite`` by default,
``services.results.sqlite_audit``), or in the plant's PostgreSQL database with the console's ``database`` setting
(``services.results.postgres.audit``: each line's trail a chain of its own); the rows and their chain are the
same. Rows are only ever added: every login (accepted or not), logout, station command (start, abort, home,
jog), export and change of the console's accounts. Each row is chained to the one before it: its ``hash`` is the
SHA-256 of the previous row's hash (64 zeros for the first) followed by the row's canonical JSON (every field but
``hash``, keys sorted, no spaces: ``shared.chain``, whose helpers the results index chains its rows with too), so
a row changed, removed or put in between breaks the chain from there on, and ``verify`` names the first row that
does not follow. Triggers refuse UPDATE and DELETE, so the programs that write it can only append. The chain
shows edits made without the key to every later row's hash, not a writer who rewrites the whole trail from the
changed row on, nor a tail cut off: keep the head (``linecal audit verify`` prints its hash and row number)
somewhere else to see that too.

Several processes may append at once (the console, ``linecal console user``): each append reads the last row
and writes the next in one transaction no other append interleaves.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.results.database import DatabaseError, backend
from shared.chain import GENESIS, ChainCheck, Link, canonical_json, chain_hash, walk
from shared.errors import DataError

__all__ = ["ACTIONS", "AUDIT_FILE", "GENESIS", "AuditEntry", "AuditTrail", "ChainCheck", "canonical_json",
           "chain_hash"]

AUDIT_FILE = "audit.sqlite"
#: What a row may record; ``linecal audit --action`` takes these.
ACTIONS = ("login", "logout", "start", "abort", "home", "jog", "export", "user.add", "user.passwd",
           "user.remove")
#: Characters each text field keeps (a field given longer is cut, saying so).
LIMITS = {"user": 64, "role": 16, "source": 80, "action": 16, "target": 200, "outcome": 32, "detail": 1000}


@dataclass(frozen=True)
class AuditEntry:
    seq: int
    #: ISO 8601, UTC, microseconds: rows sort by it as text.
    at: str
    user: str
    role: str
    #: The client's address (``203.0.113.7``), or ``cli`` for a command run on the server.
    source: str
    action: str
    #: What the action was done to: a station id, a unit serial and run, a user name.
    target: str
    #: ``ok``, ``failed``, ``refused`` (the station said no), ``denied`` (the role may not), ``locked`` ...
    outcome: str
    detail: str
    prev: str
    hash: str

    def body(self) -> dict[str, Any]:
        """The row as it is hashed: every field but ``hash``."""
        out = asdict(self)
        del out["hash"]
        return out


def utc_text(when: datetime) -> str:
    """An instant as the trail writes it (a naive one is UTC)."""
    when = when if when.tzinfo is not None else when.replace(tzinfo=UTC)
    return when.astimezone(UTC).isoformat(timespec="microseconds")


def _bounded(name: str, value: str) -> str:
    limit = LIMITS[name]
    if len(value) <= limit:
        return value
    tail = f"...({len(value)} chars)"
    return value[: limit - len(tail)] + tail if limit > 2 * len(tail) else value[:limit]


@dataclass(frozen=True)
class AuditQuery:
    """The filters of ``AuditTrail.entries``, as one SELECT for either back-end."""

    user: str | None = None
    action: str | None = None
    #: ``utc_text`` of the earliest instant.
    since: str | None = None
    limit: int | None = None
    newest_first: bool = False

    def sql(self, columns: str, mark: str, scope: tuple[str, str] | None = None) -> tuple[str, list[Any]]:
        """The statement and its arguments; ``mark`` is the driver's placeholder, ``scope`` a first condition."""
        conditions: list[tuple[str, str | None]] = [scope] if scope is not None else []
        conditions += [(f'"user" = {mark}', self.user), (f"action = {mark}", self.action),
                       (f"at >= {mark}", self.since)]
        where = [condition for condition, value in conditions if value is not None]
        args: list[Any] = [value for _, value in conditions if value is not None]
        q = f"SELECT {columns} FROM audit" + (" WHERE " + " AND ".join(where) if where else "")
        q += " ORDER BY seq DESC" if self.newest_first or self.limit is not None else " ORDER BY seq"
        if self.limit is not None:
            q += f" LIMIT {mark}"
            args.append(self.limit)
        return q, args


class AuditTrail:
    """The trail in ``path`` (SQLite), or, with ``database``, the trail of line ``trail`` in that database.
    ``create``: make the file (0600) if it is not there (its folder must exist: the results directory, which
    the results service makes), or bring the database's schema to this linecal's."""

    def __init__(self, path: Path, create: bool = True, *, database: str | None = None, trail: str = "line") -> None:
        self.path = path
        try:
            self._db = backend(database).open_audit(path, trail, create)
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc
        self.where = self._db.where

    def append(self, *, user: str, role: str, source: str, action: str, target: str = "", outcome: str,
               detail: str = "", at: datetime | None = None) -> AuditEntry:
        """Add one row, chained to the last one; returns it as written."""
        if action not in ACTIONS:
            raise DataError(f"{action!r} is not an audited action; expected one of {', '.join(ACTIONS)}")
        fields = {"user": user, "role": role, "source": source, "action": action, "target": target,
                  "outcome": outcome, "detail": detail}
        texts = {k: _bounded(k, v) for k, v in fields.items()}
        when = utc_text(at if at is not None else datetime.now(UTC))

        def make(seq: int, prev: str) -> AuditEntry:
            partial = AuditEntry(seq=seq, at=when, prev=prev, hash="", **texts)
            return AuditEntry(**{**asdict(partial), "hash": chain_hash(prev, partial.body())})

        try:
            return self._db.append(make)
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc

    def entries(self, *, user: str | None = None, action: str | None = None, since: datetime | None = None,
                limit: int | None = None, newest_first: bool = False) -> list[AuditEntry]:
        """Rows matching every filter given (``since``: at or after that instant), oldest first unless
        ``newest_first``; at most ``limit`` (the newest ones when both are given)."""
        query = AuditQuery(user, action, utc_text(since) if since is not None else None, limit, newest_first)
        try:
            rows = self._db.select(query)
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc
        return rows if newest_first or limit is None else rows[::-1]

    def row(self, seq: int) -> AuditEntry | None:
        try:
            return self._db.row(seq)
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc

    def verify(self) -> ChainCheck:
        """Walk the whole chain: numbers without gaps from 1, each row's ``prev`` the hash of the one before it,
        each ``hash`` its own."""
        try:
            rows = self._db.ordered()
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc
        return walk(Link(e.seq, e.prev, e.hash, e.body()) for e in rows)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> AuditTrail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
