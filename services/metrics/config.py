"""Where a service serves its metrics and health endpoints (the ``[metrics]`` table of its file)."""

from __future__ import annotations

from pydantic import Field

from shared.frozen import Frozen


class MetricsConfig(Frozen):
    """Off unless a file turns it on (the shipped files do, each service on its own port): a service started
    with built-in defaults opens no port. Bound to loopback by default, where a Prometheus or an agent on the
    line server scrapes it; give ``host = "0.0.0.0"`` for a Prometheus elsewhere on the plant's network."""

    enabled: bool = False
    host: str = "127.0.0.1"
    #: 0: any free port (the tests); the bound one is the endpoint's ``port``.
    port: int = Field(default=0, ge=0, le=65535)
