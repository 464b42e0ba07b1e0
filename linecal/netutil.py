"""Loopback endpoints for an in-process line."""

from __future__ import annotations

import socket


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` on a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
