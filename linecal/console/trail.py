"""The console's side of the audit trail (``services.results.audit``): each login, logout, command and export
written as a row, off the event loop, and said in the console's log on one line."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from linecal.console.users import Role
from services.results.audit import AuditEntry, AuditTrail
from shared.errors import DataError
from shared.logtext import printable

log = logging.getLogger("linecal.console")
#: Outcomes said at warning level in the log (the rest at info).
_WARN = frozenset({"failed", "denied", "throttled", "locked"})


@dataclass(frozen=True)
class Principal:
    """Who a request is from: the account's name and role, the client's address."""

    user: str
    role: Role
    source: str


class ConsoleAudit:
    def __init__(self, trail: AuditTrail) -> None:
        self.trail = trail

    async def record(self, who: Principal | None, *, action: str, outcome: str, target: str = "", detail: str = "",
                     user: str = "", source: str = "") -> AuditEntry | None:
        """Append one row (``who``, or ``user`` and ``source`` for a login not yet anyone's); the row, or None if
        the trail could not be written (logged: the action itself is not undone)."""
        name = who.user if who is not None else user
        role = who.role.value if who is not None else ""
        where = who.source if who is not None else source
        level = logging.WARNING if outcome in _WARN else logging.INFO
        log.log(level, "audit: %s%s from %s: %s %s%s%s", printable(name, 64), f" ({role})" if role else "",
                printable(where, 80), action, printable(target, 100) + " " if target else "", outcome,
                f": {printable(detail)}" if detail else "")
        try:
            return await asyncio.to_thread(self.trail.append, user=name, role=role, source=where, action=action,
                                           target=target, outcome=outcome, detail=detail)
        except DataError as exc:
            log.critical("the audit trail could not record %s by %s: %s", action, printable(name, 64), exc)
            return None
