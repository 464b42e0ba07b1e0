"""One place that opens a Zenoh session from configuration (router, peer or client)."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import zenoh

from shared.errors import BusError
from shared.frozen import Frozen


class BusConfig(Frozen):
    """How a process joins the line's bus. On a line: one router, everything else a client."""

    mode: Literal["router", "peer", "client"] = "client"
    connect: list[str] = []
    listen: list[str] = []
    multicast_scouting: bool = False
    #: Client/peer: keep retrying the connect endpoints so a process may start before the router. False (a
    #: command-line client): one attempt, whatever the configuration file says.
    connect_retry: bool = True
    #: A Zenoh configuration file (json5) read first; the fields above are applied on top of it.
    config_file: Path | None = None

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file is not None:
            try:
                conf = zenoh.Config.from_file(str(self.config_file))
            except zenoh.ZError as exc:
                raise BusError(f"Zenoh configuration file {self.config_file} is invalid: {exc}") from exc
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        no_shared_memory(conf)  # whatever the file says
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            if self.connect_retry and self.mode != "router":
                # wait for the router instead of failing at start-up; reconnect when it comes back
                conf.insert_json5("connect/timeout_ms", json.dumps(-1))
                conf.insert_json5("connect/exit_on_failure", json.dumps(False))
        if not self.connect_retry and self.mode == "client":
            # tried once, also when the endpoints are a file's that says to wait for the router (a secure
            # line's client files do, for the services)
            conf.insert_json5("connect/timeout_ms", json.dumps(0))
            conf.insert_json5("connect/exit_on_failure", json.dumps(True))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        return conf


def no_shared_memory(conf: zenoh.Config) -> None:
    """Turn Zenoh's shared-memory transport off in ``conf``. With it on (Zenoh's default) a process maps a
    16 MiB pool of each process on its machine that sent it a message over 3 KB; a sender killed and started
    again leaves its pool in /dev/shm and mapped in every receiver, which then map its new one too: 16 MiB
    more in each process per restart, for good."""
    conf.insert_json5("transport/shared_memory/enabled", "false")


def open_session(config: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(config.zenoh_config())
    except zenoh.ZError as exc:
        raise BusError(
            f"cannot open a Zenoh {config.mode} session (connect {config.connect or '-'}, listen "
            f"{config.listen or '-'}): {exc}. Check that the endpoints are free / reachable."
        ) from exc


def open_session_unless(config: BusConfig, stop: threading.Event, poll_s: float = 0.1) -> zenoh.Session | None:
    """``open_session``, given up when ``stop`` is set first (a signal's handler sets it): None then.

    A client that waits for its router blocks in Zenoh's open, in native code, until the router answers, and
    Python runs a signal's handler only between its own steps: a service stopped while its router is down
    would not stop. Opened on a thread of its own, the main thread keeps waiting on ``stop`` too; a thread
    still opening when it is given up is left to the process's exit."""
    done = threading.Event()
    got: list[zenoh.Session | BaseException] = []

    def open_it() -> None:
        try:
            got.append(open_session(config))
        except BaseException as exc:  # handed to the caller's thread
            got.append(exc)
        finally:
            done.set()

    threading.Thread(target=open_it, name="bus open", daemon=True).start()
    while not done.wait(poll_s):
        if stop.is_set():
            return None
    result = got[0]
    if isinstance(result, BaseException):
        raise result
    return result


log = logging.getLogger("linecal.bus")


def router_events(session: zenoh.Session, on_change: Callable[[bool, str], None]) -> Any:
    """Call ``on_change(up, router id)`` when the session loses its router (``up`` False) and when it has one
    again (Zenoh reconnects by itself), from Zenoh's thread. Returns the listener; keep it as long as the
    session."""

    def on_event(event: Any) -> None:
        transport = getattr(event, "transport", None)
        if transport is None or str(getattr(transport, "whatami", "")).lower().find("router") < 0:
            return
        on_change(event.kind != zenoh.SampleKind.DELETE, str(transport.zid))

    return session.info.declare_transport_events_listener(on_event)


def watch_bus(session: zenoh.Session, who: str) -> Any:
    """Log one line when the process loses its router and one when it has it again. Returns the listener;
    keep it as long as the session."""

    def on_change(up: bool, router: str) -> None:
        if up:
            log.info("%s is on the bus (router %s)", who, router)
        else:
            log.warning("%s lost the bus (router %s gone); waiting for it to come back", who, router)

    return router_events(session, on_change)
