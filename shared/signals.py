"""Stopping a long-running command cleanly on SIGINT or SIGTERM (systemd's stop, Ctrl-C)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable


def stop_on_signals(on_stop: Callable[[str], None] | None = None) -> threading.Event:
    """An event set by SIGINT or SIGTERM; then ``on_stop`` is called with the signal's name. Installed before
    a service starts: a stop that comes while it is still starting (building solvers takes seconds) ends it
    cleanly instead of killing it."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()
        if on_stop is not None:
            on_stop(signal.Signals(signum).name)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop
