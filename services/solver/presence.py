"""Which stations are on the bus, from their liveliness tokens, since when a station is gone, and how often
each came on the bus. A token that goes is not yet a crash: a router restart or a network hiccup takes every
token away for a moment, and the station, still running, comes back with its runs. Only a station still
gone after ``rejoin_grace_s`` has lost its runs; one that came back tells by its retained runs which of its
runs it still makes (``services.solver.assembler``, ``services.solver.verification_hold``). While the solver
itself has no router, nobody's absence counts: the stations' grace starts again when it is back."""

from __future__ import annotations

import threading
import time


class StationPresence:
    """Thread-safe: the intake's thread writes it, the verification timer and the adopter read it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._gone_since: dict[str, float] = {}
        self._arrivals: dict[str, int] = {}
        self._offline = False

    def came(self, station: str) -> bool:
        """The station's token came; True if it comes back after it was seen leaving."""
        with self._lock:
            self._alive.add(station)
            self._arrivals[station] = self._arrivals.get(station, 0) + 1
            return self._gone_since.pop(station, None) is not None

    def left(self, station: str) -> None:
        with self._lock:
            self._alive.discard(station)
            self._gone_since.setdefault(station, time.monotonic())

    def bus(self, up: bool) -> None:
        """The solver lost its router (``up`` False) or has one again: the stations still gone then have their
        whole grace from now."""
        with self._lock:
            self._offline = not up
            if up:
                now = time.monotonic()
                self._gone_since = dict.fromkeys(self._gone_since, now)

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def arrivals(self, station: str) -> int:
        """How often the station's token came on the bus so far (a new session, or the same one after a
        blip): a run that saw fewer arrivals than now saw its station come back."""
        with self._lock:
            return self._arrivals.get(station, 0)

    def gone_for(self, station: str) -> float | None:
        """Seconds since the station left the bus (or since the solver has its router again); None while it
        is on it, was never seen leaving, or the solver itself is off the bus."""
        with self._lock:
            since = None if self._offline else self._gone_since.get(station)
        return None if since is None else time.monotonic() - since
