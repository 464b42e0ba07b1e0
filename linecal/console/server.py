"""The console as a running thing: its bus session, the line view, the application on uvicorn.

``linecal console`` serves in the foreground; ``linecal demo --console`` and the tests start it in a thread
(``Console.start``) and stop it with ``close``.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from typing import Any

import uvicorn
import zenoh
from pydantic import ValidationError

from linecal.console.app import create_app
from linecal.console.config import ConsoleConfig, check_exposure
from linecal.console.live import LineView
from linecal.console.metrics import console_registry
from linecal.console.trail import ConsoleAudit
from linecal.console.users import Accounts
from services.metrics.endpoint import MetricsEndpoint
from services.metrics.health import bus_problems
from shared.bus import open_session
from shared.errors import BusError, ConfigError, DataError
from shared.wire.commands import COMMAND, CommandReply, send_command
from shared.wire.keys import LineKeys

log = logging.getLogger("linecal.console")
#: Seconds uvicorn lets open event streams finish when it stops.
SHUTDOWN_GRACE_S = 1


def query_command(session: zenoh.Session, line: str, station: str, payload: dict[str, Any],
                  timeout_s: float) -> dict[str, Any]:
    """Send one command (a JSON object of ``shared.wire.commands``) to a station; its reply as JSON. A payload
    that is not a command is a ``DataError``; no answer or a broken one is a refusal saying why."""
    try:
        command = COMMAND.validate_python(payload)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        raise DataError(f"not a station command ({where}: {first['msg']}); see shared/wire/commands.py") from exc
    try:
        reply = send_command(session, line, station, command, timeout_s)
    except BusError as exc:
        return CommandReply(accepted=False, reason=str(exc)).model_dump()
    return reply.model_dump()


class _Server(uvicorn.Server):
    """uvicorn's server, calling ``on_started`` once its sockets listen (uvicorn has no event for it)."""

    on_started: Callable[[], None] | None = None

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started and self.on_started is not None:
            self.on_started()


def _check_tls_files(cfg: ConsoleConfig) -> None:
    for what, path in (("certificate", cfg.tls_cert_file), ("key", cfg.tls_key_file)):
        if path is not None and not path.is_file():
            raise ConfigError(f"the console's TLS {what} {path} does not exist; `linecal deploy certs` writes "
                              "console-https.pem and console-https.key, install them and name them in "
                              "tls_cert_file and tls_key_file")


class Console:
    """The console on its own Zenoh client session. ``accounts`` None: no logins (loopback only). ``port`` is
    the bound one once started (0 in the file: any free port)."""

    def __init__(self, cfg: ConsoleConfig, accounts: Accounts | None) -> None:
        check_exposure(cfg, accounts is not None)
        _check_tls_files(cfg)
        self.cfg = cfg
        self.keys = LineKeys(cfg.line)
        self.trail = cfg.audit_trail()  # before the bus: a console that cannot audit does not serve
        log.info("console of line %s joining the bus (%s); it waits for the router", cfg.line,
                 ", ".join(cfg.bus.connect) or "configuration file")
        try:
            self.session = open_session(cfg.bus)
        except BaseException:
            self.trail.close()
            raise
        try:
            self.view = LineView(self.session, cfg.line, cfg.stations, cfg.slots_per_station)
        except BusError:
            self.session.close()
            self.trail.close()
            raise
        self.stopping = threading.Event()
        self.app = create_app(cfg, self.view, self.send_command, audit=ConsoleAudit(self.trail), accounts=accounts,
                              stopping=self.stopping)
        self.server = _Server(uvicorn.Config(
            self.app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False,
            timeout_graceful_shutdown=SHUTDOWN_GRACE_S, lifespan="off", server_header=False,
            ssl_certfile=cfg.tls_cert_file, ssl_keyfile=cfg.tls_key_file))
        self._thread: threading.Thread | None = None
        self.metrics = console_registry(self.view)
        try:
            self.endpoint = MetricsEndpoint(cfg.metrics, self.metrics, self._not_alive, self._not_ready,
                                            "console") if cfg.metrics.enabled else None
        except BaseException:
            self.view.close()
            self.session.close()
            self.trail.close()
            raise

    def _not_alive(self) -> str:
        if self._thread is not None and not self._thread.is_alive() and not self.stopping.is_set():
            return "its web server stopped"
        return ""

    def _not_ready(self) -> list[str]:
        """What keeps the console from serving the line now (its ``/readyz``)."""
        out = [] if self.server.started else ["its web server is not serving yet"]
        if not self.cfg.results_dir.is_dir():
            out.append(f"the results directory {self.cfg.results_dir} is not there")
        return out + bus_problems(self.session)

    def send_command(self, station: str, payload: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        return query_command(self.session, self.cfg.line, station, payload, timeout_s)

    @property
    def port(self) -> int:
        for server in getattr(self.server, "servers", []):
            for sock in server.sockets:
                return int(sock.getsockname()[1])
        return self.cfg.port

    @property
    def url(self) -> str:
        host = self.cfg.host if ":" not in self.cfg.host else f"[{self.cfg.host}]"
        return f"{'https' if self.cfg.tls else 'http'}://{host}:{self.port}/"

    def start(self, timeout_s: float = 30.0) -> str:
        """Serve in a thread; returns the URL once the socket listens."""
        self._thread = threading.Thread(target=self.server.run, name="console http", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)  # uvicorn has no started event to wait on
        if not self.server.started:
            self.close()
            raise ConfigError(f"the console could not serve on {self.cfg.host}:{self.cfg.port}: is the port in use? "
                              "Choose another `port` in the console's file")
        return self.url

    def serve_forever(self) -> None:
        """In the foreground until SIGINT/SIGTERM (uvicorn's own signal handling). It says where it serves
        once its socket listens: whoever waits for that line can connect at once."""
        self.server.on_started = lambda: log.info("console of line %s on %s", self.cfg.line, self.url)
        self.server.run()
        if not self.server.started:
            raise ConfigError(f"the console could not serve on {self.cfg.host}:{self.cfg.port}: is the port in use? "
                              "Choose another `port` in the console's file")

    def close(self) -> None:
        self.stopping.set()
        if self.endpoint is not None:
            self.endpoint.close()
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.view.close()
        with suppress(zenoh.ZError):
            self.session.close()
        self.app.state.store.close()
        self.trail.close()
