"""A solver that cannot go on withdraws its token and its process exits non-zero instead of hanging."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.cli import _serve
from services.solver.service import SolverConfig, SolverService
from shared.bus import BusConfig
from shared.wire.keys import LineKeys


def _solvers_alive(s: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in s.liveliness().get(LineKeys("f").solvers_alive, timeout=5) if r.ok is not None]


def test_a_dead_batch_thread_withdraws_the_solver_and_says_why(client: Callable[[], zenoh.Session]) -> None:
    solver = SolverService(client(), SolverConfig(line="f", warm_poses=9))
    told = threading.Event()
    try:
        watcher = client()
        assert _solvers_alive(watcher) == [LineKeys("f").solver_alive("solver-1")]
        solver.on_fatal(told.set)
        solver._ready.put(object())  # type: ignore[arg-type]  # a bug: not a run; the batch thread dies on it
        assert told.wait(30) and "batch thread died" in solver.fatal_reason
        # the token's withdrawal reaches the router a moment after the undeclare: ask again until it has
        deadline = time.monotonic() + 20
        while _solvers_alive(watcher) and time.monotonic() < deadline:
            pass
        assert _solvers_alive(watcher) == []  # the other solvers may take its runs over now
        assert solver.status()["fatal"] == solver.fatal_reason
        late = threading.Event()
        solver.on_fatal(late.set)  # a hook added afterwards is told at once
        assert late.is_set()
    finally:
        solver.close()


class _Fatal:
    """A service that fails once it is watched."""

    fatal_reason = ""

    def __init__(self, _session: zenoh.Session, _cfg: Any) -> None:
        self.closed = False

    def on_fatal(self, hook: Callable[[], None]) -> None:
        self.fatal_reason = "the intake thread died"
        hook()

    def close(self) -> None:
        self.closed = True


class _Fine(_Fatal):
    def on_fatal(self, hook: Callable[[], None]) -> None:
        threading.Timer(0.0, hook).start()  # stands in for SIGTERM: a stop that is not an error


def test_the_service_process_exits_1_on_a_fatal_error_and_0_on_a_stop(router: str) -> None:
    cfg = SolverConfig(line="f", bus=BusConfig(connect=[router]))
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert _serve(cfg, _Fatal, "solver") == 1
        assert _serve(cfg, _Fine, "solver") == 0
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
