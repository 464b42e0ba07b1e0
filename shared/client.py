"""A command-line client's session on the line's router: tried once, and a router that is away said plainly;
and the one option every command that joins the bus takes for the identity it joins as (``--zenoh-config``)."""

from __future__ import annotations

import argparse
from pathlib import Path

import zenoh

from shared.bus import BusConfig, open_session
from shared.errors import BusError, ConfigError
from shared.wire.commands import NoAnswerError

#: The option naming the Zenoh client file a command joins the bus with (on a secure line: whose identity).
CLIENT_FILE_OPTION = "--zenoh-config"


def add_client_file_option(parser: argparse.ArgumentParser, example: str) -> None:
    """``--zenoh-config FILE`` on a command that joins the bus; ``example`` names the client file it takes on a
    secure line (``client-lookup.json5``)."""
    parser.add_argument(
        CLIENT_FILE_OPTION, dest="zenoh_config", type=Path, metavar="FILE",
        help=f"the Zenoh client file (json5) to join the bus with, on a secure line the identity's own ({example} "
             "of `linecal deploy certs`); it takes the place of [bus] config_file, and its router endpoints are "
             "used unless --connect (or a configuration file's [bus] connect) gives others")


def with_client_file(bus: BusConfig, connect: list[str] | None, client_file: Path | None, *,
                     keeps_connect: bool) -> BusConfig:
    """``bus`` with the command line's ``--connect`` and ``--zenoh-config``. ``keeps_connect``: ``bus`` came from
    a file the user gave, whose ``connect`` still applies on top of a client file given; otherwise (built-in
    defaults) the client file's own endpoints are used."""
    update: dict[str, object] = {}
    if client_file is not None:
        if not client_file.is_file():
            raise ConfigError(f"{CLIENT_FILE_OPTION} {client_file}: no such file; give a Zenoh client file (json5), "
                              "e.g. the client-<identity>.json5 `linecal deploy certs` wrote for this program")
        update["config_file"] = client_file.resolve()
        if not keeps_connect:
            update["connect"] = []
    if connect:
        update["connect"] = list(connect)
    return bus.model_copy(update=update) if update else bus


def bus_where(config: BusConfig) -> str:
    """Where ``config`` connects, for a message: its endpoints, or those of its client file."""
    if config.connect:
        return ", ".join(config.connect)
    return f"the endpoints of {config.config_file}" if config.config_file else "?"


def open_client(config: BusConfig) -> zenoh.Session:
    """A client session on the router(s) of ``config``, tried once: a router that cannot be reached is
    ``NoAnswerError`` (exit 3, no answer), said in our words rather than Zenoh's."""
    config = config.model_copy(update={"connect_retry": False})
    config.zenoh_config()  # a bad configuration file is bad input (exit 2), not a router that is away
    try:
        return open_session(config)
    except BusError as exc:
        raise NoAnswerError(f"cannot reach the router at {bus_where(config)}: is it running?") from exc
