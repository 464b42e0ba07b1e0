"""The control charts of the results directory (``charts.py``), kept between requests: each record's rig
values are read once (a filed record never changes) and a station's charts are made again only when its
rows in the index changed, so that the line page asking after every filed run costs one index read.

Everything here blocks (SQLite, files): the application calls it off the event loop.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from linecal.console.charts import rig_values, shown_runs, station_charts, station_runs
from linecal.console.config import ControlCharts
from services.results.reader import unit_folder
from services.results.store import IndexRow
from services.results.unit_folder import UnitFolder
from shared.errors import DataError

log = logging.getLogger("linecal.console")


@dataclass(frozen=True)
class _Made:
    """A station's charts, made from its rows as they were then (their count and the newest: rows are only
    added), and the records they read."""

    rows: tuple[int, str]
    charts: dict[str, Any]
    paths: frozenset[str]


class ControlCache:
    """Every station's charts for the settings ``cfg``; safe to call from several threads (one makes them)."""

    def __init__(self, cfg: ControlCharts) -> None:
        self.cfg = cfg
        self._values: dict[str, dict[str, float]] = {}
        self._made: dict[str, _Made] = {}
        self._lock = threading.Lock()

    def _read(self, out: Path, rows: Iterable[IndexRow]) -> dict[str, dict[str, float]]:
        got = {}
        for r in rows:
            if r.path not in self._values:
                try:
                    self._values[r.path] = rig_values(UnitFolder(unit_folder(r)).record())
                except (OSError, DataError, ValueError) as exc:  # left out, read again next time
                    log.warning("control charts: the record of %s run %s cannot be read (%s); `linecal results "
                                "verify` checks the directory", r.unit_serial, r.run_id, exc)
                    continue
            got[r.path] = self._values[r.path]
        return got

    def stations(self, out: Path, rows: Iterable[IndexRow]) -> list[dict[str, Any]]:
        """Every station's charts (``charts.station_charts``), by station id, from the index rows of ``out``;
        a station with no run on file (or none since its ``baseline_from``) is left out."""
        by_station: dict[str, list[IndexRow]] = {}
        for r in rows:
            by_station.setdefault(r.station, []).append(r)
        with self._lock:
            made: dict[str, _Made] = {}
            changed = len(by_station) != len(self._made)
            for sid, mine in sorted(by_station.items()):
                key = (len(mine), mine[-1].path)
                old = self._made.get(sid)
                if old is None or old.rows != key:
                    changed = True
                    runs = station_runs(mine, self.cfg.baseline_from).get(sid, [])
                    shown = [r for _, run in shown_runs(runs, self.cfg) for r in run.rows]
                    charts = station_charts(sid, runs, self._read(out, shown), self.cfg)
                    old = _Made(key, charts, frozenset(r.path for r in shown))
                made[sid] = old
            self._made = made
            if changed:  # only the records the charts show are kept
                keep = frozenset().union(*(m.paths for m in made.values()))
                self._values = {p: v for p, v in self._values.items() if p in keep}
        return [m.charts for m in made.values() if m.charts["runs"]]
