"""Readiness checks the services share: a bus session that is open and reaches a router."""

from __future__ import annotations

import zenoh


def bus_problems(session: zenoh.Session) -> list[str]:
    """What keeps ``session`` from carrying the service's messages now (empty: it can)."""
    if session.is_closed():
        return ["its bus session is closed"]
    try:
        routers = list(session.info.routers_zid())
    except zenoh.ZError as exc:
        return [f"its bus session cannot say which routers it reaches: {exc}"]
    return [] if routers else ["its bus session reaches no router (is the router running?)"]
