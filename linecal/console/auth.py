"""Logging in and out of the console, and the middleware that puts a name behind every request.

Every route but the login page (and the style sheet and icon it shows) needs a session: a page asked for
without one is sent to ``/login?next=<page>``, anything else is answered 401. Passwords are checked with
argon2id off the event loop, two at a time at most (each takes tens of MiB for a moment). Each login is
written to the audit trail, ok or not; a failure is logged with its source address, and the ``LoginLimiter``
makes repeated failures wait and then locks them out. A console started without accounts (``--no-auth``,
loopback only) lets every request through as user ``local``, role engineer, and still audits what it does.
"""

from __future__ import annotations

import asyncio
import html
import math
from pathlib import Path
from urllib.parse import parse_qs, quote

from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, RedirectResponse, Response
from starlette.types import ASGIApp, Receive, Scope, Send

from linecal.console.sessions import LoginLimiter, Sessions
from linecal.console.trail import ConsoleAudit, Principal
from linecal.console.users import Accounts, Role
from shared.logtext import printable

COOKIE = "linecal_session"
#: What a browser may fetch before logging in: the login page and what it shows (and logout, which ends a
#: session that may have ended already).
PUBLIC = frozenset({"/login", "/logout", "/static/style.css", "/favicon.ico"})
#: The user every request of a console without accounts is recorded as.
LOCAL_USER = "local"
#: Bytes a login form may have; password checks at once.
LOGIN_BODY_MAX = 4096
CONCURRENT_CHECKS = 2
_SCOPE_KEY = "linecal.principal"


def principal(request: Request) -> Principal:
    """Who sent ``request`` (the middleware put it there)."""
    who = request.scope.get(_SCOPE_KEY)
    if not isinstance(who, Principal):
        raise RuntimeError("the console's Auth middleware did not run for this request")
    return who


def source_of(scope: Scope) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


def _is_page(scope: Scope) -> bool:
    path: str = scope["path"]
    return scope["method"] == "GET" and not path.startswith(("/api/", "/files/", "/export/", "/static/"))


def safe_next(value: str | None) -> str:
    """A place on this console to go after logging in: a path of it, never another site."""
    if not value or not value.startswith("/") or value.startswith(("//", "/\\")) or any(
            not c.isprintable() or c in "\\" for c in value) or value.split("?")[0] in ("/login", "/logout"):
        return "/"
    return value


class Auth:
    """ASGI middleware: the request's session (its cookie), or the login page, or 401."""

    def __init__(self, app: ASGIApp, sessions: Sessions, accounts: Accounts | None) -> None:
        self.app = app
        self.sessions = sessions
        self.accounts = accounts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.accounts is None:
            scope[_SCOPE_KEY] = Principal(LOCAL_USER, Role.ENGINEER, source_of(scope))
            await self.app(scope, receive, send)
            return
        if scope["path"] in PUBLIC:
            await self.app(scope, receive, send)
            return
        token = Request(scope).cookies.get(COOKIE)
        session = self.sessions.get(token, self.accounts.get) if token else None
        if session is not None:
            scope[_SCOPE_KEY] = Principal(session.user, session.role, source_of(scope))
            await self.app(scope, receive, send)
            return
        response: Response
        if _is_page(scope):
            here = scope["path"] + (f"?{scope['query_string'].decode('latin-1')}" if scope.get("query_string") else "")
            ended = "&ended=1" if token else ""
            response = RedirectResponse(f"/login?next={quote(here, safe='')}{ended}", status_code=303)
        else:
            response = JSONResponse({"error": "not logged in, or the session ended: log in again at /login"},
                                    status_code=401)
        if token:
            response.delete_cookie(COOKIE, path="/")
        await response(scope, receive, send)


class Login:
    """``GET``/``POST /login`` and ``POST /logout``."""

    def __init__(self, accounts: Accounts | None, sessions: Sessions, limiter: LoginLimiter, audit: ConsoleAudit,
                 template: Path, tls: bool) -> None:
        self.accounts = accounts
        self.sessions = sessions
        self.limiter = limiter
        self.audit = audit
        self.template = template.read_text(encoding="utf-8")
        self.tls = tls
        self._checks = asyncio.Semaphore(CONCURRENT_CHECKS)

    def _page(self, next_url: str, message: str = "", status: int = 200, user: str = "",
              headers: dict[str, str] | None = None) -> Response:
        text = (self.template.replace("{next}", html.escape(next_url)).replace("{user}", html.escape(user))
                .replace("{message}", html.escape(message)).replace("{message_hidden}", "" if message else "hidden"))
        return HTMLResponse(text, status_code=status, headers={"Cache-Control": "no-store", **(headers or {})})

    async def page(self, request: Request) -> Response:
        if self.accounts is None:
            return RedirectResponse("/", status_code=303)
        params = request.query_params
        message = "Your session has ended: log in again." if params.get("ended") else ""
        if self.accounts.problem:
            message = "No one can log in just now: the console's accounts file needs an engineer's attention."
        return self._page(safe_next(params.get("next")), message)

    async def submit(self, request: Request) -> Response:
        if self.accounts is None:
            return RedirectResponse("/", status_code=303)
        body = await request.body()
        if len(body) > LOGIN_BODY_MAX:
            return PlainTextResponse(f"413: a login form is under {LOGIN_BODY_MAX} bytes", status_code=413)
        form = parse_qs(body.decode("utf-8", "replace"), max_num_fields=8)
        user = (form.get("user") or [""])[0].strip()
        password = (form.get("password") or [""])[0]
        next_url = safe_next((form.get("next") or ["/"])[0])
        source = source_of(request.scope)
        shown = printable(user, 64)
        verdict = self.limiter.check(source, user)
        if not verdict.allowed:
            wait = math.ceil(verdict.wait_s)
            what = "locked out" if verdict.locked else "held back"
            if verdict.first:  # the further ones are counted and said with the next failure
                await self.audit.record(None, user=shown, source=source, action="login",
                                        outcome="locked" if verdict.locked else "throttled",
                                        detail=f"{verdict.by} {what} for {wait} s more; the password was not "
                                               "checked (further attempts meanwhile are counted, not each written)")
            message = (f"Too many failed logins from this {'address' if verdict.by == 'address' else 'account'}: "
                       f"try again in {wait} s.")
            return self._page(next_url, message, 429, user, {"Retry-After": str(wait)})
        async with self._checks:
            account = await asyncio.to_thread(self.accounts.verify, user, password) if user and password else None
        if account is None:
            failures, held = self.limiter.failed(source, user)
            why = "empty user name or password" if not (user and password) else (
                "wrong password" if self.accounts.get(user) is not None else "no such account")
            before = f"; {held} attempt(s) held back before it" if held else ""
            await self.audit.record(None, user=shown, source=source, action="login", outcome="failed",
                                    detail=f"{why}; {failures} failure(s) in a row{before}")
            return self._page(next_url, "Wrong user name or password.", 401, user)
        self.limiter.succeeded(source, user)
        token = self.sessions.open(account, source)
        who = Principal(account.name, account.role, source)
        await self.audit.record(who, action="login", outcome="ok")
        response = RedirectResponse(next_url, status_code=303)
        response.set_cookie(COOKIE, token, httponly=True, samesite="strict", secure=self.tls, path="/")
        return response

    async def logout(self, request: Request) -> Response:
        token = request.cookies.get(COOKIE)
        session = self.sessions.close(token) if token else None
        if session is not None:
            who = Principal(session.user, session.role, source_of(request.scope))
            await self.audit.record(who, action="logout", outcome="ok")
        response = RedirectResponse("/login" if self.accounts is not None else "/", status_code=303)
        response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict", secure=self.tls)
        return response
