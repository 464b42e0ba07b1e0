"""A command-line client's session on the line's router: tried once, and a router that is away said plainly."""

from __future__ import annotations

import zenoh

from shared.bus import BusConfig, open_session
from shared.errors import BusError
from shared.wire.commands import NoAnswerError


def open_client(config: BusConfig) -> zenoh.Session:
    """A client session on the router(s) of ``config``, tried once: a router that cannot be reached is
    ``NoAnswerError`` (exit 3, no answer), said in our words rather than Zenoh's."""
    config = config.model_copy(update={"connect_retry": False})
    config.zenoh_config()  # a bad configuration file is bad input (exit 2), not a router that is away
    try:
        return open_session(config)
    except BusError as exc:
        where = ", ".join(config.connect) if config.connect else (
            f"the endpoints of {config.config_file}" if config.config_file else "?")
        raise NoAnswerError(f"cannot reach the router at {where}: is it running?") from exc
