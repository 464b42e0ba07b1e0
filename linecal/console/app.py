"""The console's web application (Starlette): pages, JSON endpoints, server-sent events, results files.

Every request goes through ``guard.Guard`` (its host, its origin, its size; the security headers) and then
``auth.Auth`` (its session, or the login page). What a request may do is its account's role's
(``users.PERMISSIONS``): a viewer looks, an operator also starts and aborts, an engineer also homes, jogs and
reads the audit trail. Each command, export, login and logout is written to the audit trail with who, from
where, to what and how it ended; each command carries its sender's name to the station. State-changing
requests must also carry the ``X-Linecal-Console`` header, which another site's page cannot send without the
browser asking first. Nothing here blocks the event loop: store look-ups, files, password checks, audit
rows and bus commands run in threads.
"""

from __future__ import annotations

import asyncio
import html
import json
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from linecal.console.audit_view import audit_routes
from linecal.console.auth import Auth, Login, principal
from linecal.console.chart_view import chart_routes
from linecal.console.config import ConsoleConfig
from linecal.console.guard import Guard
from linecal.console.live import LineView
from linecal.console.queries import (
    StoreAccess,
    rows_csv,
    select_rows,
    start_slots,
    unit_dir,
    validate_batch,
    yields,
)
from linecal.console.sessions import LoginLimiter, Sessions
from linecal.console.trail import ConsoleAudit, Principal
from linecal.console.users import PERMISSIONS, Accounts, may
from services.results.export import ExportFormat, export, export_name
from services.results.reader import unit_folder
from services.results.unit_folder import FILE_NAME, UnitFolder
from shared.errors import ConfigError, DataError, LinecalError
from shared.serials import SERIAL_RULE, is_valid_serial, shown
from shared.version import __version__
from shared.wire.keys import check_chunk

STATIC = Path(__file__).parent / "static"
#: Header every state-changing request must carry (see the module's docstring).
ACTION_HEADER = "x-linecal-console"
#: How often an event stream looks for a change (s), and sends a comment so proxies keep it open.
SSE_POLL_S = 0.2
SSE_KEEPALIVE_S = 10.0
COMMANDS = ("start", "abort", "home", "jog")

CommandSender = Callable[[str, dict[str, Any], float], dict[str, Any]]


class Stopping(Protocol):
    def is_set(self) -> bool: ...


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def json_errors(handler: Callable[[Request], Awaitable[Response]]) -> Callable[[Request], Awaitable[Response]]:
    async def run(request: Request) -> Response:
        try:
            return await handler(request)
        except (DataError, ConfigError) as exc:
            return error(400, str(exc))
        except LinecalError as exc:
            return error(503, str(exc))
    return run


async def body_json(request: Request) -> Any:
    try:
        return json.loads(await request.body())
    except ValueError as exc:
        raise DataError("the request body is not JSON") from exc


def denied(who: Principal, action: str) -> JSONResponse:
    return error(403, f"{who.user} is {who.role.value}: a {who.role.value} may not {action}; ask an engineer for "
                      "an account with that role")


def _command_payload(body: dict[str, Any], ordered: list[str] | None, who: Principal) -> tuple[dict[str, Any], str]:
    """What goes to the station (the sender's name set here, never taken from the page) and the audit's detail."""
    payload = {k: v for k, v in body.items() if k != "user"}
    if ordered is not None:
        payload["serials"] = {str(i): s for i, s in enumerate(ordered)}
        detail = " ".join(f"{i}={s}" for i, s in enumerate(ordered) if s)
    elif body["command"] == "abort":
        detail = str(body.get("reason", "operator"))
    elif body["command"] == "jog":
        detail = ", ".join(f"{k} {body.get(k, 0)}" for k in ("pan_deg", "roll_deg", "tilt_deg"))
    else:
        detail = ""
    payload["user"] = who.user
    return payload, detail


def create_app(cfg: ConsoleConfig, view: LineView, send_command: CommandSender, *, audit: ConsoleAudit,
               accounts: Accounts | None, stopping: Stopping | None = None,
               clock: Callable[[], float] = time.monotonic,
               now: Callable[[], datetime] = lambda: datetime.now(UTC)) -> Starlette:
    """The application. ``send_command(station, payload, timeout_s)`` returns the station's reply; ``accounts``
    None serves without logins (loopback only, see ``config.check_exposure``); ``stopping`` (an event) ends the
    event streams when the server shuts down; ``clock`` times sessions and login back-off; ``now`` is the present
    the yield by hour counts back from."""
    store = StoreAccess(cfg.results_dir, cfg.database)
    sessions = Sessions(cfg.login, clock)
    login = Login(accounts, sessions, LoginLimiter(cfg.login, clock), audit, STATIC / "login.html", cfg.tls)
    stations = frozenset(cfg.stations) if cfg.stations is not None else None
    template = (STATIC / "page.html").read_text(encoding="utf-8")

    def page(name: str, permission: str = "view") -> Callable[[Request], Awaitable[Response]]:
        """Every page is the one shell (header, navigation, who is logged in) running its own module."""
        async def serve(request: Request) -> Response:
            who = principal(request)
            if not may(who.role, permission):
                return HTMLResponse(f"<p>403: a {html.escape(who.role.value)} may not see this page.</p>", 403)
            text = (template.replace("{page}", name).replace("{title}", name.capitalize())
                    .replace("{user}", html.escape(who.user)).replace("{role}", who.role.value)
                    .replace("{permissions}", " ".join(sorted(PERMISSIONS[who.role])))
                    .replace("{audit_hidden}", "" if may(who.role, "audit") else "hidden")
                    .replace("{logout_hidden}", "" if accounts is not None else "hidden"))
            return HTMLResponse(text, headers={"Cache-Control": "no-store"})
        return serve

    async def favicon(request: Request) -> Response:
        # browsers ask every page for /favicon.ico; an SVG answers it (they read the type, not the name)
        return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml",
                            headers={"Cache-Control": "max-age=86400"})

    async def me(request: Request) -> Response:
        who = principal(request)
        return JSONResponse({"user": who.user, "role": who.role.value,
                             "permissions": sorted(PERMISSIONS[who.role])})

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

    @json_errors
    async def validate(request: Request) -> Response:
        body = await body_json(request)
        serials = body.get("serials") if isinstance(body, dict) else None
        if not isinstance(serials, list) or not all(isinstance(s, str) for s in serials):
            raise DataError('expected {"serials": ["SN-1", "", ...]}, one string per slot ("" for an empty slot)')
        return JSONResponse(await asyncio.to_thread(lambda: validate_batch(serials, store.maybe())))

    async def command(request: Request) -> Response:
        who = principal(request)
        sid = request.path_params["sid"]
        body: Any = None
        try:
            if request.headers.get(ACTION_HEADER) != "1":
                return error(403, f"a station command needs the {ACTION_HEADER} header (sent by the console's pages)")
            check_chunk(sid, "station id")
            if stations is not None and sid not in stations:
                return error(404, f"{sid} is not a station of line {cfg.line} (the console's `stations`)")
            body = await body_json(request)
            if not isinstance(body, dict) or body.get("command") not in COMMANDS:
                raise DataError('expected {"command": "start" | "abort" | "home" | "jog", ...}')
            name = body["command"]
            if not may(who.role, name):
                await audit.record(who, action=name, target=sid, outcome="denied", detail=f"role {who.role.value}")
                return denied(who, name)
            ordered = start_slots(body.get("serials"), view.slots_of(sid)) if name == "start" else None
            if ordered is not None:
                checked = validate_batch(ordered, None)  # at most a station's slots: cheap, no store
                if not checked["ok"]:
                    problems = [f"slot {s['slot']}: {s['error']}" for s in checked["slots"] if s["error"]]
                    raise DataError("; ".join(problems) or checked["error"])
        except (DataError, ConfigError) as exc:
            if isinstance(body, dict) and body.get("command") in COMMANDS:
                await audit.record(who, action=body["command"], target=sid, outcome="invalid", detail=str(exc))
            return error(400, str(exc))
        payload, detail = _command_payload(body, ordered, who)
        try:
            reply = await asyncio.to_thread(send_command, sid, payload, cfg.command_timeout_s)
        except DataError as exc:  # not a command of the contract (a field the station would refuse)
            await audit.record(who, action=name, target=sid, outcome="invalid", detail=str(exc))
            return error(400, str(exc))
        accepted = bool(reply.get("accepted"))
        said = detail if accepted else "; ".join(x for x in (detail, str(reply.get("reason", ""))) if x)
        run = f" run {reply['run_id']}" if reply.get("run_id") else ""
        await audit.record(who, action=name, target=f"{sid}{run}", outcome="ok" if accepted else "refused", detail=said)
        if ordered is not None and accepted:
            view.batch_started(sid, {i: s for i, s in enumerate(ordered)}, str(reply.get("run_id", "")))
        return JSONResponse(reply)

    @json_errors
    async def results(request: Request) -> Response:
        params = dict(request.query_params)
        rows = await asyncio.to_thread(lambda: select_rows(store.get(), params))
        return JSONResponse({"rows": [asdict(r) for r in rows], "yield": yields(rows)})

    @json_errors
    async def results_csv(request: Request) -> Response:
        params = dict(request.query_params)
        text = await asyncio.to_thread(lambda: rows_csv(select_rows(store.get(), params)))
        await audit.record(principal(request), action="export", target="results.csv", outcome="ok",
                           detail=str(request.query_params))
        return Response(text, media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": 'attachment; filename="linecal-results.csv"'})

    def _history(serial: str) -> list[dict[str, Any]]:
        st = store.get()
        out = []
        for row in st.list(serial)[::-1]:
            folder = UnitFolder(unit_folder(row))
            try:
                record = folder.record()
                files = folder.files()
            except OSError as exc:
                raise DataError(f"the index names {row.path} but its record cannot be read: {exc.strerror}") from exc
            out.append({"row": asdict(row), "record": record.model_dump(mode="json"),
                        "failed_checks": record.failed_checks(), "files": files})
        return out

    @json_errors
    async def unit(request: Request) -> Response:
        serial = request.path_params["serial"]
        if not is_valid_serial(serial):
            return error(404, f"{shown(serial)} is not a unit serial ({SERIAL_RULE})")
        history = await asyncio.to_thread(_history, serial)
        if not history:
            return error(404, f"no calibration of {serial} is on file")
        return JSONResponse({"serial": serial, "history": history})

    async def unit_file(request: Request) -> Response:
        serial, run_id, name = (request.path_params[k] for k in ("serial", "run_id", "name"))
        if not (FILE_NAME.fullmatch(name) and is_valid_serial(serial) and FILE_NAME.fullmatch(run_id)):
            return PlainTextResponse("404: no such file", status_code=404)
        try:
            folder = UnitFolder(await asyncio.to_thread(lambda: unit_dir(store.get(), serial, run_id)))
        except DataError as exc:
            return PlainTextResponse(f"503: {exc}", status_code=503)
        path = await asyncio.to_thread(folder.file, name)  # nothing outside a unit's folder
        if path is None:
            return PlainTextResponse("404: no such file", status_code=404)
        headers = None
        if request.query_params.get("download"):
            headers = {"Content-Disposition": f'attachment; filename="{serial}-{run_id}-{name}"'}
            await audit.record(principal(request), action="export", target=f"{serial}/{run_id}/{name}", outcome="ok",
                               detail="download")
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

        def read() -> Any:
            folder = UnitFolder(unit_dir(store.get(), serial, run_id))
            return folder.record() if folder.exists() else None
        try:
            record = await asyncio.to_thread(read)
        except (DataError, OSError, ValueError) as exc:
            return PlainTextResponse(f"503: {exc}", status_code=503)
        if record is None:
            return PlainTextResponse("404: no such calibration", status_code=404)
        await audit.record(principal(request), action="export", target=f"{serial}/{run_id}", outcome="ok",
                           detail=f"format {fmt.value}")
        return Response(export(record, fmt, __version__), media_type="text/plain; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{export_name(record, fmt)}"'})

    routes = [
        Route("/", page("line")),
        Route("/results", page("results")),
        Route("/unit/{serial}", page("unit")),
        Route("/station/{sid}", page("station")),
        Route("/charts", page("charts")),
        Route("/audit", page("audit", "audit")),
        Route("/login", login.page),
        Route("/login", login.submit, methods=["POST"]),
        Route("/logout", login.logout, methods=["POST"]),
        Route("/favicon.ico", favicon),
        Route("/api/me", me),
        Route("/api/line", line),
        Route("/api/events", events),
        Route("/api/validate", validate, methods=["POST"]),
        Route("/api/station/{sid}/command", command, methods=["POST"]),
        Route("/api/results", results),
        Route("/api/results.csv", results_csv),
        Route("/api/unit/{serial}", unit),
        *audit_routes(audit.trail),
        *chart_routes(store, cfg.control, now),
        Route("/files/{serial}/{run_id}/{name}", unit_file),
        Route("/export/{serial}/{run_id}", unit_export),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, middleware=[Middleware(Guard, cfg=cfg),
                                               Middleware(Auth, sessions=sessions, accounts=accounts)])
    app.state.store = store
    app.state.sessions = sessions
    return app
