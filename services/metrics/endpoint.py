"""One HTTP server per service: ``/metrics`` (Prometheus text format), ``/healthz`` (liveness: 200 while the
service can go on, 503 with why once it cannot, so a supervisor restarts it) and ``/readyz`` (readiness: 200
when it can do its work now, e.g. its bus session is open and reaches a router and its store is writable;
503 naming what is missing). A thread of its own, so a slow scrape never holds up a fit or a filing."""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

from services.metrics.config import MetricsConfig
from shared.errors import ConfigError

log = logging.getLogger("linecal.metrics")

#: Why the service cannot go on ("" while it can).
Liveness = Callable[[], str]
#: What keeps the service from doing its work now (empty when ready).
Readiness = Callable[[], list[str]]


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        srv = self.server
        try:
            if path == "/metrics":
                self._send(200, generate_latest(srv.registry), CONTENT_TYPE_LATEST)
            elif path == "/healthz":
                why = srv.live()
                self._send(503 if why else 200, (f"not alive: {why}\n" if why else "ok\n").encode())
            elif path == "/readyz":
                missing = srv.ready()
                self._send(503 if missing else 200,
                           ("not ready: " + "; ".join(missing) + "\n" if missing else "ready\n").encode())
            else:
                self._send(404, b"not found: /metrics, /healthz and /readyz are served here\n")
        except Exception as exc:  # a collector's bug answers 500, it does not end the server
            log.exception("%s %s failed", srv.who, path)
            self._send(500, f"{type(exc).__name__}: {exc}\n".encode())

    def do_HEAD(self) -> None:  # probes that only look at the status
        self._head_only = True
        self.do_GET()

    def _send(self, status: int, body: bytes, content_type: str = "text/plain; charset=utf-8") -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if not getattr(self, "_head_only", False):
            self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s: " + format, self.server.who, *args)  # a scrape every 15 s is not worth a log line


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, address: tuple[str, int], registry: CollectorRegistry, live: Liveness, ready: Readiness,
                 who: str) -> None:
        self.registry = registry
        self.live = live
        self.ready = ready
        self.who = who
        if ":" in address[0]:  # an IPv6 address ("::1", "::")
            self.address_family = socket.AF_INET6
        super().__init__(address, _Handler)


class MetricsEndpoint:
    """Serves ``registry`` and the two health answers on ``config.host``:``config.port`` until ``close``."""

    def __init__(self, config: MetricsConfig, registry: CollectorRegistry, live: Liveness, ready: Readiness,
                 who: str) -> None:
        try:
            self._server = _Server((config.host, config.port), registry, live, ready, who)
        except OSError as exc:
            raise ConfigError(f"the {who} cannot serve its metrics on {config.host}:{config.port}: "
                              f"{exc.strerror or exc}; choose another `port` (or `host`) in the [metrics] table of "
                              "its file, or set enabled = false") from exc
        self.host = config.host
        self.port = int(self._server.server_address[1])
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name=f"{who} metrics", daemon=True)
        self._thread.start()
        log.info("%s serves /metrics, /healthz and /readyz on http://%s:%d/", who, config.host, self.port)

    @property
    def url(self) -> str:
        host = self.host if ":" not in self.host else f"[{self.host}]"
        return f"http://{host}:{self.port}/"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=10)
