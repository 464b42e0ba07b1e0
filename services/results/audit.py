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

from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path

from services.results.audit_rows import AuditEntry, AuditQuery, bounded, utc_text
from services.results.backends import backend
from services.results.database import DatabaseError
from shared.chain import GENESIS, ChainCheck, Link, canonical_json, chain_hash, walk
from shared.errors import DataError

__all__ = ["ACTIONS", "AUDIT_FILE", "GENESIS", "AuditEntry", "AuditQuery", "AuditTrail", "ChainCheck",
           "canonical_json", "chain_hash", "utc_text"]

AUDIT_FILE = "audit.sqlite"
#: What a row may record; ``linecal audit --action`` takes these.
ACTIONS = ("login", "logout", "start", "abort", "home", "jog", "export", "user.add", "user.passwd",
           "user.remove")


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
        texts = {k: bounded(k, v) for k, v in fields.items()}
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
