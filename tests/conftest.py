"""Shared fixtures: a real Zenoh router on a free loopback port, and sessions connected to it."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator

import pytest
import zenoh

from shared.bus import BusConfig, open_session


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--honesty-dir", default=None,
                     help="keep the honesty suite's simulated units in this directory and reuse them")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def router() -> Iterator[str]:
    """A router session listening on ``tcp/127.0.0.1:<free port>``; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusConfig(mode="router", listen=[endpoint]))
    yield endpoint
    session.close()


@pytest.fixture
def client(router: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Open client sessions to the router; all are closed at the end of the test."""
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = open_session(BusConfig(connect=[router]))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()
