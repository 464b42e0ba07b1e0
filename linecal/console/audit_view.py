"""The audit trail's JSON for the console's audit page (engineers only): rows newest first with the filters of
``linecal audit`` (user, action, since), and the check of the hash chain."""

from __future__ import annotations

import asyncio
from dataclasses import asdict
from datetime import UTC, datetime

from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from linecal.console.auth import principal
from linecal.console.users import may
from services.results.audit import ACTIONS, AuditTrail
from shared.errors import DataError
from shared.serials import shown

#: Rows one page of the audit trail shows by default, and at most.
DEFAULT_ROWS = 200
MAX_ROWS = 1000


def _filters(request: Request) -> dict[str, object]:
    q = request.query_params
    action = q.get("action") or None
    if action is not None and action not in ACTIONS:
        raise DataError(f"action={shown(action)} is not an audited action; expected one of {', '.join(ACTIONS)}")
    since_text = q.get("since") or None
    since = None
    if since_text is not None:
        try:
            since = datetime.fromisoformat(since_text)
        except ValueError:
            raise DataError(f"since={shown(since_text)} is not a date; expected YYYY-MM-DD or an ISO 8601 "
                            "time") from None
        since = since if since.tzinfo is not None else since.replace(tzinfo=UTC)
    limit_text = q.get("limit") or str(DEFAULT_ROWS)
    if not limit_text.isdigit() or not 1 <= int(limit_text) <= MAX_ROWS:
        raise DataError(f"limit={shown(limit_text)}: give 1 to {MAX_ROWS} rows")
    return {"user": q.get("user") or None, "action": action, "since": since, "limit": int(limit_text)}


def audit_routes(trail: AuditTrail) -> list[Route]:
    async def rows(request: Request) -> Response:
        who = principal(request)
        if not may(who.role, "audit"):
            return JSONResponse({"error": f"a {who.role.value} may not read the audit trail"}, status_code=403)
        try:
            filters = _filters(request)
        except DataError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        found = await asyncio.to_thread(lambda: trail.entries(newest_first=True, **filters))  # type: ignore[arg-type]
        return JSONResponse({"rows": [asdict(r) for r in found], "limit": filters["limit"]})

    async def verify(request: Request) -> Response:
        who = principal(request)
        if not may(who.role, "audit"):
            return JSONResponse({"error": f"a {who.role.value} may not read the audit trail"}, status_code=403)
        check = await asyncio.to_thread(trail.verify)
        return JSONResponse({**asdict(check), "ok": check.ok})

    return [Route("/api/audit", rows), Route("/api/audit/verify", verify)]
