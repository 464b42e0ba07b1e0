"""The console's web application (Starlette): pages, JSON endpoints, server-sent events, results files.

Every route sits behind the credentials of the configuration (none on a loopback-only console without any).
State-changing requests (station commands) must carry the ``X-Linecal-Console`` header, which a page of
another site cannot send without the browser asking first, so a logged-in browser cannot be made to start
or abort a run from elsewhere.
"""

from __future__ import annotations

import asyncio
import base64
import csv
import hmac
import io
import json
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import asdict
from datetime import date
from pathlib import Path
from typing import Any, Protocol

from starlette.applications import Starlette
from starlette.datastructures import QueryParams
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send

from linecal.console.config import ConsoleConfig
from linecal.console.live import LineView
from services.results.export import ExportFormat, export, export_name
from services.results.store import IndexRow, ResultStore
from services.results.unit_folder import FILE_NAME, UnitFolder
from shared.batch import Entry, batch_problems
from shared.errors import ConfigError, DataError, LinecalError
from shared.serials import SERIAL_RULE, is_valid_serial, shown
from shared.version import __version__
from shared.wire.keys import check_chunk

STATIC = Path(__file__).parent / "static"
COOKIE = "linecal_console"
#: Header every state-changing request must carry (see the module's docstring).
ACTION_HEADER = "x-linecal-console"
#: A file name the file routes serve: one plain name, no directory part, not hidden.
VERDICTS = ("PASS", "FAIL", "ERROR", "UNRATED")
#: How often an event stream looks for a change (s), and sends a comment so proxies keep it open.
SSE_POLL_S = 0.2
SSE_KEEPALIVE_S = 10.0

CommandSender = Callable[[str, dict[str, Any], float], dict[str, Any]]


class Stopping(Protocol):
    def is_set(self) -> bool: ...


class StoreAccess:
    """The results directory, opened read-only on first use: the console may start before the results
    service has made it, and must never create it."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._store: ResultStore | None = None

    def get(self) -> ResultStore:
        if self._store is None:
            self._store = ResultStore(self.out, create=False)
        return self._store

    def close(self) -> None:
        if self._store is not None:
            self._store.close()


def _unauthorized(basic: bool) -> Response:
    headers = {"WWW-Authenticate": 'Basic realm="linecal console"'} if basic else {}
    return PlainTextResponse("401: this console needs its credentials (the token, or the user and password of "
                             "its configuration)", status_code=401, headers=headers)


class Auth:
    """ASGI middleware: a bearer token (header, cookie, or once ``?token=`` which sets the cookie) or HTTP
    basic credentials. Without credentials configured everything passes (loopback only, see config)."""

    def __init__(self, app: ASGIApp, cfg: ConsoleConfig) -> None:
        self.app = app
        self.cfg = cfg

    def _ok(self, request: Request) -> bool:
        cfg = self.cfg
        header = request.headers.get("authorization", "")
        if cfg.token is not None:
            given = header.removeprefix("Bearer ") if header.startswith("Bearer ") else request.cookies.get(COOKIE)
            if given is not None and hmac.compare_digest(given.encode(), cfg.token.encode()):
                return True
        if cfg.user is not None and cfg.password is not None and header.startswith("Basic "):
            try:
                user, _, password = base64.b64decode(header[6:], validate=True).decode().partition(":")
            except (ValueError, UnicodeDecodeError):
                return False
            return hmac.compare_digest(user.encode(), cfg.user.encode()) & hmac.compare_digest(
                password.encode(), cfg.password.encode())
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.cfg.has_credentials:
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        token = request.query_params.get("token")
        if token is not None and self.cfg.token is not None and hmac.compare_digest(
                token.encode(), self.cfg.token.encode()):
            rest = QueryParams([(k, v) for k, v in request.query_params.multi_items() if k != "token"])
            url = request.url.path + (f"?{rest}" if str(rest) else "")
            response: Response = RedirectResponse(url, status_code=303)
            response.set_cookie(COOKIE, token, httponly=True, samesite="strict")
            await response(scope, receive, send)
            return
        if not self._ok(request):
            await _unauthorized(self.cfg.user is not None)(scope, receive, send)
            return
        await self.app(scope, receive, send)


def validate_batch(serials: list[str], store: ResultStore | None) -> dict[str, Any]:
    """Per slot: ``ok`` (a valid serial or an empty slot), ``error`` (why not, by the batch rule of
    ``shared.batch``), ``retest`` (a PASS of this serial is on file). The batch is ``ok`` when every slot is and
    at least one holds a unit."""
    batch = batch_problems([Entry(str(i), raw.strip()) for i, raw in enumerate(serials)], None)
    slots: list[dict[str, Any]] = []
    for i, raw in enumerate(serials):
        serial = raw.strip()
        error = batch.problems.get(i, "")
        retest = bool(serial and not error and store is not None
                      and any(r.verdict == "PASS" for r in store.list(serial)))
        slots.append({"slot": i, "serial": serial, "empty": serial == "", "ok": not error, "error": error,
                      "retest": retest})
    ok = not batch.problems and bool(batch.serials)
    problem = "" if ok or batch.problems else "no serial given: scan at least one unit"
    return {"ok": ok, "slots": slots, "error": problem}


def _date_arg(params: QueryParams, name: str) -> str | None:
    value = params.get(name) or None
    if value is not None:
        try:
            date.fromisoformat(value)
        except ValueError as exc:
            raise DataError(f"{name}={shown(value)} is not a date; expected YYYY-MM-DD") from exc
    return value


def select_rows(store: ResultStore, params: QueryParams) -> list[IndexRow]:
    """The index rows matching ``serial`` (substring, any case), ``station``, ``from``/``to`` (dates of
    ``ended_at``, inclusive) and ``verdict``; newest first."""
    serial = (params.get("serial") or "").strip().lower()
    station = params.get("station") or ""
    verdict = params.get("verdict") or ""
    if verdict and verdict not in VERDICTS:
        raise DataError(f"verdict={shown(verdict)} is not a verdict; expected one of {', '.join(VERDICTS)}")
    start, end = _date_arg(params, "from"), _date_arg(params, "to")
    rows = [r for r in store.list()
            if (not serial or serial in r.unit_serial.lower()) and (not station or r.station == station)
            and (not verdict or r.verdict == verdict) and (start is None or r.ended_at[:10] >= start)
            and (end is None or r.ended_at[:10] <= end)]
    return rows[::-1]


def yields(rows: list[IndexRow]) -> dict[str, list[dict[str, Any]]]:
    """PASS count over all calibrations of the selection, per station and per day (of ``ended_at``)."""
    def group(key: Callable[[IndexRow], str]) -> list[dict[str, Any]]:
        out: dict[str, list[int]] = {}
        for r in rows:
            n = out.setdefault(key(r), [0, 0])
            n[0] += r.verdict == "PASS"
            n[1] += 1
        return [{"key": k, "passed": p, "total": t, "yield": p / t} for k, (p, t) in sorted(out.items())]
    return {"station": group(lambda r: r.station), "day": group(lambda r: r.ended_at[:10])}


CSV_COLUMNS = ("unit_serial", "run_id", "station", "line", "verdict", "ended_at", "path")


def rows_csv(rows: list[IndexRow]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([getattr(r, c) for c in CSV_COLUMNS])
    return buf.getvalue()


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _json_errors(handler: Callable[[Request], Awaitable[Response]]) -> Callable[[Request], Awaitable[Response]]:
    async def run(request: Request) -> Response:
        try:
            return await handler(request)
        except (DataError, ConfigError) as exc:
            return _error(400, str(exc))
        except LinecalError as exc:
            return _error(503, str(exc))
    return run


def create_app(cfg: ConsoleConfig, view: LineView, send_command: CommandSender,
               stopping: Stopping | None = None) -> Starlette:
    """The application. ``send_command(station, payload, timeout_s)`` returns the station's reply;
    ``stopping`` (an event) ends the event streams when the server shuts down."""
    store = StoreAccess(cfg.results_dir)

    template = (STATIC / "page.html").read_text(encoding="utf-8")

    def page(name: str) -> Callable[[Request], Awaitable[Response]]:
        """Every page is the one shell (header, navigation, live-connection notice) running its own module."""
        html = template.replace("{page}", name).replace("{title}", name.capitalize())

        async def serve(request: Request) -> Response:
            return HTMLResponse(html, headers={"Cache-Control": "no-store"})
        return serve

    async def favicon(request: Request) -> Response:
        # browsers ask every page for /favicon.ico; an SVG answers it (they read the type, not the name)
        return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml",
                            headers={"Cache-Control": "max-age=86400"})

    async def line(request: Request) -> Response:
        return JSONResponse(view.snapshot())

    async def events(request: Request) -> Response:
        async def stream() -> AsyncIterator[str]:
            last, quiet = -1, 0.0
            yield "retry: 1000\n\n"
            while stopping is None or not stopping.is_set():
                if view.version != last:
                    snap = view.snapshot()
                    last = snap["version"]
                    quiet = 0.0
                    yield f"data: {json.dumps(snap, separators=(',', ':'))}\n\n"
                elif quiet >= SSE_KEEPALIVE_S:
                    quiet = 0.0
                    yield ": keep-alive\n\n"
                if await request.is_disconnected():
                    return
                await asyncio.sleep(SSE_POLL_S)
                quiet += SSE_POLL_S
        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def _body(request: Request) -> Any:
        try:
            return await request.json()
        except ValueError as exc:
            raise DataError("the request body is not JSON") from exc

    def _open_store() -> ResultStore | None:
        try:
            return store.get()
        except DataError:
            return None  # no results directory yet: nothing is on file

    @_json_errors
    async def validate(request: Request) -> Response:
        body = await _body(request)
        serials = body.get("serials") if isinstance(body, dict) else None
        if not isinstance(serials, list) or not all(isinstance(s, str) for s in serials):
            raise DataError('expected {"serials": ["SN-1", "", ...]}, one string per slot ("" for an empty slot)')
        return JSONResponse(validate_batch(serials, _open_store()))

    @_json_errors
    async def command(request: Request) -> Response:
        if request.headers.get(ACTION_HEADER) != "1":
            return _error(403, f"a station command needs the {ACTION_HEADER} header (sent by the console's pages)")
        sid = check_chunk(request.path_params["sid"], "station id")
        body = await _body(request)
        if not isinstance(body, dict) or body.get("command") not in ("start", "abort", "home", "jog"):
            raise DataError('expected {"command": "start" | "abort" | "home" | "jog", ...}')
        serials: dict[int, str] = {}
        if body["command"] == "start":
            given = body.get("serials")
            if not isinstance(given, dict) or not all(isinstance(v, str) for v in given.values()):
                raise DataError('a start needs "serials": {"0": "SN-1", "1": ""} ("" for an empty slot)')
            try:
                serials = {int(k): v.strip() for k, v in given.items()}
            except ValueError as exc:
                raise DataError("slot numbers must be integers") from exc
            ordered = [serials.get(i, "") for i in range(max(serials, default=-1) + 1)]
            checked = validate_batch(ordered, None)
            if not checked["ok"]:
                problems = [f"slot {s['slot']}: {s['error']}" for s in checked["slots"] if s["error"]]
                raise DataError("; ".join(problems) or checked["error"])
            body = {"command": "start", "serials": {str(k): v for k, v in serials.items()}}
        reply = await asyncio.to_thread(send_command, sid, body, cfg.command_timeout_s)
        if body["command"] == "start" and reply.get("accepted"):
            view.batch_started(sid, {k: v for k, v in serials.items()}, str(reply.get("run_id", "")))
        return JSONResponse(reply)

    @_json_errors
    async def results(request: Request) -> Response:
        rows = select_rows(store.get(), request.query_params)
        return JSONResponse({"rows": [asdict(r) for r in rows], "yield": yields(rows)})

    @_json_errors
    async def results_csv(request: Request) -> Response:
        rows = select_rows(store.get(), request.query_params)
        return Response(rows_csv(rows), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": 'attachment; filename="linecal-results.csv"'})

    @_json_errors
    async def unit(request: Request) -> Response:
        serial = request.path_params["serial"]
        if not is_valid_serial(serial):
            return _error(404, f"{shown(serial)} is not a unit serial ({SERIAL_RULE})")
        st = store.get()
        history = []
        for row in st.list(serial)[::-1]:
            folder = UnitFolder.of(st.out, row.unit_serial, row.run_id)
            try:
                record = folder.record()
                files = folder.files()
            except OSError as exc:
                raise DataError(f"the index names {row.path} but its record cannot be read: {exc.strerror}") from exc
            history.append({"row": asdict(row), "record": record.model_dump(mode="json"),
                            "failed_checks": record.failed_checks(), "files": files})
        if not history:
            return _error(404, f"no calibration of {serial} is on file")
        return JSONResponse({"serial": serial, "history": history})

    async def unit_file(request: Request) -> Response:
        serial, run_id, name = (request.path_params[k] for k in ("serial", "run_id", "name"))
        if not (FILE_NAME.fullmatch(name) and is_valid_serial(serial) and FILE_NAME.fullmatch(run_id)):
            return PlainTextResponse("404: no such file", status_code=404)
        try:
            out = store.get().out
            folder = UnitFolder.of(out, serial, run_id)
        except DataError as exc:
            return PlainTextResponse(f"503: {exc}", status_code=503)
        path = folder.file(name)  # nothing outside a unit's folder
        if path is None:
            return PlainTextResponse("404: no such file", status_code=404)
        headers = {"Content-Disposition": f'attachment; filename="{serial}-{run_id}-{name}"'} \
            if request.query_params.get("download") else None
        return FileResponse(path, headers=headers)

    async def unit_export(request: Request) -> Response:
        """A unit's calibration for its firmware (``linecal results export``'s formats), as a download."""
        serial, run_id = request.path_params["serial"], request.path_params["run_id"]
        try:
            fmt = ExportFormat(request.query_params.get("format", "json"))
        except ValueError:
            return PlainTextResponse(f"400: format must be one of {', '.join(f.value for f in ExportFormat)}",
                                     status_code=400)
        if not (is_valid_serial(serial) and FILE_NAME.fullmatch(run_id)):
            return PlainTextResponse("404: no such calibration", status_code=404)
        try:
            folder = UnitFolder.of(store.get().out, serial, run_id)
            if not folder.exists():
                return PlainTextResponse("404: no such calibration", status_code=404)
            record = folder.record()
        except (DataError, OSError, ValueError) as exc:
            return PlainTextResponse(f"503: {exc}", status_code=503)
        name = export_name(record, fmt)
        return Response(export(record, fmt, __version__), media_type="text/plain; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    routes = [
        Route("/", page("line")),
        Route("/results", page("results")),
        Route("/unit/{serial}", page("unit")),
        Route("/station/{sid}", page("station")),
        Route("/favicon.ico", favicon),
        Route("/api/line", line),
        Route("/api/events", events),
        Route("/api/validate", validate, methods=["POST"]),
        Route("/api/station/{sid}/command", command, methods=["POST"]),
        Route("/api/results", results),
        Route("/api/results.csv", results_csv),
        Route("/api/unit/{serial}", unit),
        Route("/files/{serial}/{run_id}/{name}", unit_file),
        Route("/export/{serial}/{run_id}", unit_export),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, middleware=[Middleware(Auth, cfg=cfg)])
    app.state.store = store
    return app
