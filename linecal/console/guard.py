"""What every request and response of the console goes through before the application sees it.

* **Host** must be one of the console's names (``allowed_hosts``): a page of another site whose name was
  pointed at the console's address (DNS rebinding) is answered 421, never served.
* **Origin** of a state-changing request (POST), when the browser sends one, must be the console's own
  (its scheme, an allowed host, the port the request came to); so must ``Sec-Fetch-Site`` say
  ``same-origin`` when it is sent. Another site's page cannot start, abort, home or jog anything.
* **Size**: a request body over ``max_request_bytes`` is refused (413) before it is read whole; the body is
  read here and handed on, so the application never reads more than that.
* **Headers** on every response: a Content-Security-Policy that lets the pages load only the console's own
  scripts, styles, images and connections and be framed by nobody (``frame-ancestors 'none'``, and
  ``X-Frame-Options: DENY`` for older browsers), no sniffing, no referrer to other sites (``same-origin``:
  with ``no-referrer`` a browser sends ``Origin: null`` on the console's own login form);
  ``Strict-Transport-Security`` when the console speaks TLS.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
from collections.abc import Iterable
from contextlib import suppress
from urllib.parse import urlsplit

from starlette.datastructures import Headers
from starlette.responses import PlainTextResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from linecal.console.config import ConsoleConfig, is_loopback
from shared.logtext import printable

log = logging.getLogger("linecal.console")

CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
       "font-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'")
HSTS = "max-age=31536000"
SECURITY_HEADERS = [
    (b"content-security-policy", CSP.encode()),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"same-origin"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
]
_UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_WILDCARDS = frozenset({"0.0.0.0", "::", ""})


def default_hosts(bound: str) -> list[str]:
    """The names a browser may use for a console bound to ``bound``: that address (and the loopback names for a
    loopback one), or for every address (``0.0.0.0``, ``::``) this machine's host names and addresses."""
    names = {bound.lower()} - _WILDCARDS
    if bound in _WILDCARDS or is_loopback(bound):
        names |= {"localhost", "127.0.0.1", "::1"}
    if bound in _WILDCARDS:
        host = socket.gethostname()
        names |= {host.lower(), socket.getfqdn(host).lower()}
        with suppress(OSError):  # the name does not resolve here: the names alone
            names |= {str(i[4][0]).split("%")[0].lower() for i in socket.getaddrinfo(host, None)}
    return sorted(names)


def _host_of(netloc: str) -> tuple[str, int | None]:
    """``host[:port]`` (``[v6]:port`` too) as (host lowercased, port or None); ("", None) if not one."""
    try:
        parts = urlsplit(f"//{netloc}")
        return (parts.hostname or "").lower(), parts.port
    except ValueError:
        return "", None


def _canonical(host: str) -> str:
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return host.rstrip(".")


class Guard:
    """ASGI middleware: the checks and headers of the module's docstring."""

    def __init__(self, app: ASGIApp, cfg: ConsoleConfig, hosts: Iterable[str] | None = None) -> None:
        self.app = app
        self.cfg = cfg
        given = hosts if hosts is not None else (cfg.allowed_hosts or default_hosts(cfg.host))
        self.hosts = frozenset(_canonical(h.lower().strip("[]")) for h in given)
        self.scheme = "https" if cfg.tls else "http"
        self.headers = SECURITY_HEADERS + ([(b"strict-transport-security", HSTS.encode())] if cfg.tls else [])

    def _refusal(self, scope: Scope, headers: Headers) -> tuple[int, str] | None:
        host, port = _host_of(headers.get("host", ""))
        if _canonical(host) not in self.hosts:
            log.warning("console: refused a request for host %s from %s (not one of the console's names: %s)",
                        printable(headers.get("host", "(none)"), 100), _client(scope), ", ".join(sorted(self.hosts)))
            return 421, (f"421: this console answers to {', '.join(sorted(self.hosts))}, not to "
                         f"{printable(host or '(no host)', 100)}; open it under one of those names (or add the name "
                         "to allowed_hosts in the console's file)")
        if scope["method"] not in _UNSAFE:
            return None
        origin = headers.get("origin")
        if origin is not None:
            o = urlsplit(origin) if origin != "null" else None
            o_host, o_port = _host_of(o.netloc) if o is not None else ("", None)
            default_port = 443 if self.scheme == "https" else 80
            if (o is None or o.scheme != self.scheme or _canonical(o_host) not in self.hosts
                    or (o_port or default_port) != (port or default_port)):
                log.warning("console: refused a %s to %s from %s with Origin %s (another site's page?)",
                            scope["method"], scope["path"], _client(scope), printable(origin, 100))
                return 403, "403: this request came from another site's page; only the console's own pages may send it"
        site = headers.get("sec-fetch-site")
        if site is not None and site not in ("same-origin", "none"):
            log.warning("console: refused a %s to %s from %s sent by a %s page", scope["method"], scope["path"],
                        _client(scope), printable(site, 40))
            return 403, "403: this request came from another site's page; only the console's own pages may send it"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = self.headers

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        headers = Headers(scope=scope)
        refusal = self._refusal(scope, headers)
        if refusal is not None:
            await PlainTextResponse(refusal[1], status_code=refusal[0])(scope, receive, send_with_headers)
            return
        body = await self._body(scope, headers, receive)
        if body is None:
            limit = self.cfg.max_request_bytes
            await PlainTextResponse(f"413: the request body is over {limit} bytes; a console request is far smaller",
                                    status_code=413)(scope, receive, send_with_headers)
            return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # a disconnect, for streaming responses

        await self.app(scope, replay, send_with_headers)

    async def _body(self, scope: Scope, headers: Headers, receive: Receive) -> bytes | None:
        """The whole request body, or None once it is over the limit (by its Content-Length or as it comes)."""
        limit = self.cfg.max_request_bytes
        declared = headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            return None
        if scope["method"] in ("GET", "HEAD") and declared is None and "transfer-encoding" not in headers:
            return b""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return b"".join(chunks)  # the client went away; the application sees an empty body
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def _client(scope: Scope) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "?"
