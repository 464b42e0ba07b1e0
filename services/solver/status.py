"""The running solvers' counters, asked over the bus (``linecal solver --status``)."""

from __future__ import annotations

import json
from typing import Any

from shared.bus import BusConfig
from shared.client import bus_where, open_client
from shared.wire.commands import NoAnswerError
from shared.wire.keys import LineKeys


def solver_status(bus: BusConfig, line: str) -> list[dict[str, Any]]:
    """The counters of every solver of ``line`` that answered; ``NoAnswerError`` when none did."""
    session = open_client(bus)
    try:
        answers = [r.ok.payload.to_bytes() for r in session.get(LineKeys(line).solver_status, timeout=5.0)
                   if r.ok is not None]
    finally:
        session.close()
    if not answers:
        raise NoAnswerError(f"no solver of line {line!r} answered on {bus_where(bus)}; is it running, and is the "
                            "line name right? On a secure line ask with the solver's own file or the look-up "
                            "identity's (--zenoh-config client-lookup.json5)")
    return [json.loads(a) for a in answers]
