"""What the console asks of the results directory and of a batch typed in: the store opened read-only, a batch
checked slot by slot, the index searched (every line's, with the plant's record database), yields, CSV.
Everything here blocks (the database, files): the application calls it off the event loop."""

from __future__ import annotations

import csv
import io
import threading
from collections.abc import Callable, Mapping
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any

from linecal.console.config import MAX_SLOTS
from services.results.reader import record_time, unit_folder
from services.results.store import IndexRow, ResultStore
from services.results.unit_folder import UnitFolder
from shared.batch import Entry, batch_problems
from shared.errors import DataError
from shared.serials import shown

VERDICTS = ("PASS", "FAIL", "ERROR", "UNRATED")
CSV_COLUMNS = ("unit_serial", "run_id", "station", "line", "verdict", "ended_at", "path")


class StoreAccess:
    """The results directory, opened read-only on first use: the console may start before the results
    service has made it, and never creates it. With ``database`` (the plant's record database) the index is
    every line's: the search and the retest check see units tested on any line."""

    def __init__(self, out: Path, database: str | None = None) -> None:
        self.out = out
        self.database = database
        self._store: ResultStore | None = None
        self._lock = threading.Lock()  # look-ups run on several threads at once

    def get(self) -> ResultStore:
        with self._lock:
            if self._store is None:
                self._store = ResultStore(self.out, create=False, database=self.database)
            return self._store

    def maybe(self) -> ResultStore | None:
        """The store, or None while there is no results directory yet (nothing is on file)."""
        try:
            return self.get()
        except DataError:
            return None

    def close(self) -> None:
        if self._store is not None:
            self._store.close()


def validate_batch(serials: list[str], store: ResultStore | None) -> dict[str, Any]:
    """Per slot: ``ok`` (a valid serial or an empty slot), ``error`` (why not, by the batch rule of
    ``shared.batch``), ``retest`` (a PASS of this serial is on file: one look-up for the whole batch). The
    batch is ``ok`` when every slot is and at least one holds a unit. At most ``MAX_SLOTS`` slots."""
    if len(serials) > MAX_SLOTS:
        raise DataError(f"{len(serials)} slots given; a station has at most {MAX_SLOTS}")
    batch = batch_problems([Entry(str(i), raw.strip()) for i, raw in enumerate(serials)], None)
    valid = [raw.strip() for i, raw in enumerate(serials) if raw.strip() and i not in batch.problems]
    passed = store.passed(valid) if store is not None and valid else set()
    slots: list[dict[str, Any]] = []
    for i, raw in enumerate(serials):
        serial = raw.strip()
        error = batch.problems.get(i, "")
        slots.append({"slot": i, "serial": serial, "empty": serial == "", "ok": not error, "error": error,
                      "retest": bool(serial and not error and serial in passed)})
    ok = not batch.problems and bool(batch.serials)
    problem = "" if ok or batch.problems else "no serial given: scan at least one unit"
    return {"ok": ok, "slots": slots, "error": problem}


def start_slots(given: object, slots: int) -> list[str]:
    """A start's ``serials`` (slot number as text -> serial) as one serial per slot of a station with ``slots``
    slots: every slot number is checked against that count before anything is built."""
    if not isinstance(given, dict) or not all(isinstance(v, str) for v in given.values()):
        raise DataError('a start needs "serials": {"0": "SN-1", "1": ""} ("" for an empty slot)')
    ordered = [""] * slots
    for key, serial in given.items():
        if not (isinstance(key, str) and key.isdigit() and len(key) <= 3 and int(key) < slots):
            raise DataError(f"slot {shown(key)} is not a slot of this station: it has slots 0-{slots - 1}")
        ordered[int(key)] = serial.strip()
    return ordered


def _date_arg(params: Mapping[str, str], name: str) -> str | None:
    value = params.get(name) or None
    if value is not None:
        try:
            date.fromisoformat(value)
        except ValueError as exc:
            raise DataError(f"{name}={shown(value)} is not a date; expected YYYY-MM-DD") from exc
    return value


def select_rows(store: ResultStore, params: Mapping[str, str]) -> list[IndexRow]:
    """The index rows matching ``serial`` (substring, any case), ``line``, ``station``, ``from``/``to`` (dates of
    ``ended_at``, inclusive) and ``verdict``; newest first."""
    serial = (params.get("serial") or "").strip().lower()
    line = params.get("line") or None
    station = params.get("station") or ""
    verdict = params.get("verdict") or ""
    if verdict and verdict not in VERDICTS:
        raise DataError(f"verdict={shown(verdict)} is not a verdict; expected one of {', '.join(VERDICTS)}")
    start, end = _date_arg(params, "from"), _date_arg(params, "to")
    rows = [r for r in store.list(line=line)
            if (not serial or serial in r.unit_serial.lower()) and (not station or r.station == station)
            and (not verdict or r.verdict == verdict) and (start is None or r.ended_at[:10] >= start)
            and (end is None or r.ended_at[:10] <= end)]
    return rows[::-1]


def yields(rows: list[IndexRow]) -> dict[str, list[dict[str, Any]]]:
    """PASS count over all calibrations of the selection, per station and per day (of ``ended_at``)."""
    def group(key: Callable[[IndexRow], str]) -> list[dict[str, Any]]:
        out: dict[str, list[int]] = {}
        for r in rows:
            n = out.setdefault(key(r), [0, 0])
            n[0] += r.verdict == "PASS"
            n[1] += 1
        return [{"key": k, "passed": p, "total": t, "yield": p / t} for k, (p, t) in sorted(out.items())]
    return {"station": group(lambda r: r.station), "day": group(lambda r: r.ended_at[:10])}


def unit_dir(store: ResultStore, serial: str, run_id: str) -> Path:
    """A filed unit's folder: where its row says (another line's, with the plant database), else this line's."""
    row = next((r for r in store.list(serial) if r.run_id == run_id), None)
    return unit_folder(row) if row is not None else UnitFolder.of(store.out, serial, run_id).path


def _hour(t: datetime) -> datetime:
    return t.astimezone(UTC).replace(minute=0, second=0, microsecond=0)


def yields_by_hour(rows: list[IndexRow], now: datetime, hours: int) -> dict[str, Any]:
    """PASS count over the calibrations that ended in each of the ``hours`` hours (UTC) up to ``now``'s, for
    the line and per station (a station with none in those hours is not listed); ``yield`` is None for an hour
    without calibrations."""
    end = _hour(now)
    starts = [end - timedelta(hours=hours - 1 - i) for i in range(hours)]
    at = {t: i for i, t in enumerate(starts)}
    line = [[0, 0] for _ in starts]
    per: dict[str, list[list[int]]] = {}
    for r in rows:
        i = at.get(_hour(record_time(r.ended_at, r.path)))
        if i is None:
            continue
        for counts in (line, per.setdefault(r.station, [[0, 0] for _ in starts])):
            counts[i][0] += r.verdict == "PASS"
            counts[i][1] += 1

    def hourly(counts: list[list[int]]) -> list[dict[str, Any]]:
        return [{"hour": starts[i].strftime("%Y-%m-%dT%H:00Z"), "passed": p, "total": t,
                 "yield": p / t if t else None} for i, (p, t) in enumerate(counts)]
    return {"line": hourly(line), "station": {sid: hourly(c) for sid, c in sorted(per.items())}}


def rows_csv(rows: list[IndexRow]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([getattr(r, c) for c in CSV_COLUMNS])
    return buf.getvalue()
