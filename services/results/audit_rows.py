"""The audit trail's rows as every back-end keeps them, and the one SELECT its filters make
(``services.results.audit`` appends and reads them)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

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


def bounded(name: str, value: str) -> str:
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
