"""The control charts' JSON for the console (every role may look): ``/api/control`` (every station's runs and
flags, with the yield by hour of the line and of each station; ``?station=`` one station's, with its charts)
and ``/api/control/flags`` (the stations' flags alone, for the line page), computed from the results index
(``chart_store.py``, ``queries.yields_by_hour``) off the event loop."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from datetime import datetime
from typing import Any

from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from linecal.console.chart_store import ControlCache
from linecal.console.config import ControlCharts
from linecal.console.control import D2, RULES
from linecal.console.queries import StoreAccess, yields_by_hour
from services.results.store import IndexRow
from shared.errors import ConfigError, DataError, LinecalError
from shared.wire.keys import check_chunk


def _station(request: Request) -> str | None:
    sid = request.query_params.get("station") or None
    if sid is not None:
        try:
            check_chunk(sid, "station id")
        except ConfigError as exc:
            raise DataError(str(exc)) from exc
    return sid


def _answer(build: Callable[[], dict[str, Any]]) -> Callable[[], Awaitable[Response]]:
    async def run() -> Response:
        try:
            return JSONResponse(await asyncio.to_thread(build))
        except DataError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        except LinecalError as exc:  # the store closed under it: the console is stopping
            return JSONResponse({"error": str(exc)}, status_code=503)
    return run


def chart_routes(store: StoreAccess, cfg: ControlCharts, now: Callable[[], datetime]) -> list[Route]:
    """The routes; ``now`` is the present (aware) that the yield by hour counts back from."""
    cache = ControlCache(cfg)

    def stations() -> tuple[list[IndexRow], list[dict[str, Any]]]:
        st = store.maybe()  # no results directory yet: nothing is on file
        if st is None:
            return [], []
        rows = st.list()
        return rows, cache.stations(st.out, rows)

    def overview(s: dict[str, Any]) -> dict[str, Any]:
        return {"station": s["station"], "runs": s["runs"], "flags": s["flags"]}

    async def charts(request: Request) -> Response:
        def build() -> dict[str, Any]:
            rows, found = stations()
            if station is not None:
                found = [s for s in found if s["station"] == station]
                rows = [r for r in rows if r.station == station]
            hourly = yields_by_hour(rows, now(), cfg.yield_hours)
            return {"baseline_runs": cfg.baseline_runs, "history_runs": cfg.history_runs,
                    "recent_runs": cfg.recent_runs, "d2": D2, "rules": {str(k): v for k, v in RULES.items()},
                    "stations": found if station is not None else [overview(s) for s in found],
                    "yield_by_hour": hourly}
        try:
            station = _station(request)
        except DataError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        return await _answer(build)()

    async def flags(request: Request) -> Response:
        return await _answer(lambda: {"stations": [overview(s) for s in stations()[1]]})()

    return [Route("/api/control", charts), Route("/api/control/flags", flags)]
