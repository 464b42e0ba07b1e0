"""The operator of every station in the soak: a batch file written for each station as soon as it has taken
the last one (``--serials-file``), until told to stop; then the batches not taken yet are withdrawn."""

from __future__ import annotations

import os
import threading
from pathlib import Path

#: How often the batch files are looked at, seconds (a station looks at its own every 0.5 s).
POLL_S = 0.2


class Feeder:
    """Keeps one batch waiting for each station in ``folder`` (``<station>.batch``), with fresh serials
    ``SOAK-<station>-<n>-<slot>`` for ``slots``."""

    def __init__(self, folder: Path, stations: list[str], slots: list[int]) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.stations = stations
        self.slots = slots
        self.written: dict[str, int] = dict.fromkeys(stations, 0)
        self.withdrawn = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="soak-feeder", daemon=True)

    def path(self, station: str) -> Path:
        return self.folder / f"{station}.batch"

    def start(self) -> None:
        self._thread.start()

    def _write(self, station: str) -> None:
        n = self.written[station]
        text = "".join(f"{slot}=SOAK-{station}-{n:03d}-{slot}\n" for slot in self.slots)
        tmp = self.folder / f".{station}.batch.tmp"
        tmp.write_text(text)
        os.replace(tmp, self.path(station))  # the station never reads a half-written file
        self.written[station] = n + 1

    def _loop(self) -> None:
        while not self._stop.is_set():
            for station in self.stations:
                if not self.path(station).exists():
                    self._write(station)
            self._stop.wait(POLL_S)

    def stop(self) -> None:
        """Write no more batches and withdraw those not taken yet (a rename: a station that read its file
        first runs it, and it is counted as started by the station's log)."""
        self._stop.set()
        self._thread.join(timeout=10)
        for station in self.stations:
            try:
                os.replace(self.path(station), self.folder / f"{station}.withdrawn")
            except FileNotFoundError:
                continue
            self.withdrawn += 1
