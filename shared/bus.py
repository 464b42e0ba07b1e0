"""One place that opens a Zenoh session from configuration (router, peer or client)."""

from __future__ import annotations

import json
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict

from shared.errors import BusError


class BusConfig(BaseModel):
    """How a process joins the line's bus. On a line: one router, everything else a client."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    mode: Literal["router", "peer", "client"] = "client"
    connect: list[str] = []
    listen: list[str] = []
    multicast_scouting: bool = False
    #: Client/peer: keep retrying the connect endpoints so a process may start before the router.
    connect_retry: bool = True

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            if self.connect_retry and self.mode != "router":
                # wait for the router instead of failing at start-up; reconnect when it comes back
                conf.insert_json5("connect/timeout_ms", json.dumps(-1))
                conf.insert_json5("connect/exit_on_failure", json.dumps(False))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        return conf


def open_session(config: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(config.zenoh_config())
    except zenoh.ZError as exc:
        raise BusError(
            f"cannot open a Zenoh {config.mode} session (connect {config.connect or '-'}, listen "
            f"{config.listen or '-'}): {exc}. Check that the endpoints are free / reachable."
        ) from exc
