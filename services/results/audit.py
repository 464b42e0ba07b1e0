"""The audit trail: who did what on the line, when, from where, to what, and how it ended.

One SQLite file beside the results index (``<results dir>/audit.sqlite`` by default), one table, rows only ever
added: every login (accepted or not), logout, station command (start, abort, home, jog), export and change of
the console's accounts. Each row is chained to the one before it: its ``hash`` is the SHA-256 of the previous
row's hash (64 zeros for the first) followed by the row's canonical JSON (every field but ``hash``, keys
sorted, no spaces: ``shared.chain``, whose helpers the results index chains its rows with too), so a row
changed, removed or put in between breaks the chain from there on, and ``verify`` names the first row that
does not follow. Triggers refuse UPDATE and DELETE, so the programs that
write it can only append. The chain shows edits made without the key to every later row's hash, not a writer
who rewrites the whole file from the changed row on, nor a tail cut off: keep the head (``linecal audit
verify`` prints its hash and row number) somewhere else to see that too.

Several processes may append at once (the console, ``linecal console user``): each append reads the last row
and writes the next in one immediate transaction.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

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
_COLUMNS = "seq, at, user, role, source, action, target, outcome, detail, prev, hash"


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


class AuditTrail:
    """The trail in ``path``. ``create``: make the file (0600) if it is not there; its folder must exist (the
    results directory: the results service makes it)."""

    def __init__(self, path: Path, create: bool = True) -> None:
        self.path = path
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

    def append(self, *, user: str, role: str, source: str, action: str, target: str = "", outcome: str,
               detail: str = "", at: datetime | None = None) -> AuditEntry:
        """Add one row, chained to the last one; returns it as written."""
        if action not in ACTIONS:
            raise DataError(f"{action!r} is not an audited action; expected one of {', '.join(ACTIONS)}")
        fields = {"user": user, "role": role, "source": source, "action": action, "target": target,
                  "outcome": outcome, "detail": detail}
        texts = {k: _bounded(k, v) for k, v in fields.items()}
        when = utc_text(at if at is not None else datetime.now(UTC))
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    last = self._db.execute("SELECT seq, hash FROM audit ORDER BY seq DESC LIMIT 1").fetchone()
                    seq, prev = (last[0] + 1, last[1]) if last is not None else (1, GENESIS)
                    partial = AuditEntry(seq=seq, at=when, prev=prev, hash="", **texts)
                    entry = AuditEntry(**{**asdict(partial), "hash": chain_hash(prev, partial.body())})
                    self._db.execute(f"INSERT INTO audit ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                     tuple(asdict(entry).values()))
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise DataError(f"cannot write to the audit trail {self.path}: {exc}; the file must be writable by "
                                "the console's user and its disk not full") from exc
        return entry

    def entries(self, *, user: str | None = None, action: str | None = None, since: datetime | None = None,
                limit: int | None = None, newest_first: bool = False) -> list[AuditEntry]:
        """Rows matching every filter given (``since``: at or after that instant), oldest first unless
        ``newest_first``; at most ``limit`` (the newest ones when both are given)."""
        where: list[str] = []
        args: list[Any] = []
        for column, value in (("user", user), ("action", action)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if since is not None:
            where.append("at >= ?")
            args.append(utc_text(since))
        q = f"SELECT {_COLUMNS} FROM audit" + (" WHERE " + " AND ".join(where) if where else "")
        q += " ORDER BY seq DESC" if newest_first or limit is not None else " ORDER BY seq"
        if limit is not None:
            q += " LIMIT ?"
            args.append(limit)
        with self._lock:
            try:
                rows = [AuditEntry(*r) for r in self._db.execute(q, args).fetchall()]
            except sqlite3.Error as exc:
                raise DataError(f"cannot read the audit trail {self.path}: {exc}") from exc
        return rows if newest_first or limit is None else rows[::-1]

    def row(self, seq: int) -> AuditEntry | None:
        with self._lock:
            try:
                found = self._db.execute(f"SELECT {_COLUMNS} FROM audit WHERE seq = ?", (seq,)).fetchone()
            except sqlite3.Error as exc:
                raise DataError(f"cannot read the audit trail {self.path}: {exc}") from exc
        return None if found is None else AuditEntry(*found)

    def verify(self) -> ChainCheck:
        """Walk the whole chain: numbers without gaps from 1, each row's ``prev`` the hash of the one before it,
        each ``hash`` its own."""
        with self._lock:
            try:
                cursor = self._db.execute(f"SELECT {_COLUMNS} FROM audit ORDER BY seq")
                return walk(Link(e.seq, e.prev, e.hash, e.body()) for e in (AuditEntry(*row) for row in cursor))
            except sqlite3.Error as exc:
                raise DataError(f"cannot read the audit trail {self.path}: {exc}") from exc

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> AuditTrail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
