"""Look-ups in the results index: a unit's runs, the calibration in force at a moment, its history, and the record
files their rows name (in the results directory of the line that filed them, on the host it is on).

``RecordIndex`` reads one results directory's ``index.sqlite``, or the plant database (``database``): then every
line's rows, or one line's (``line``). Its look-ups never wait for a write's fsyncs: the index has its own lock.
``ResultStore`` (``services.results.store``) is the writer built on it.
"""

from __future__ import annotations

import builtins
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar

from services.results.backends import backend
from services.results.database import DatabaseError, IndexRow, this_host
from services.results.index import INDEX_VERSION, ChainedRow
from services.results.unit_folder import RECORD_FILE
from shared.errors import DataError, LinecalError
from shared.records import CalibrationRecord, load_record
from shared.serials import check_run_id, check_serial

T = TypeVar("T")
#: Serials one ``passed`` look-up takes (SQLite's bound parameters are limited; a batch has at most 64 slots).
MAX_QUERY_SERIALS = 256


class StoreClosedError(LinecalError):
    """The store is shutting down: the request is not answered, so the sender retries elsewhere or later."""


@dataclass(frozen=True)
class HistoryEntry:
    """One run of a unit: its index row, the names of its failed checks, and why its record could not be
    read (``""`` when it could)."""

    row: IndexRow
    failed_checks: tuple[str, ...]
    problem: str = ""


def record_time(text: str, where: str = "record") -> datetime:
    """A record's ISO 8601 time as an aware instant (a time without an offset is UTC)."""
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise DataError(f"{where}: time {text!r} is not ISO 8601 (e.g. 2026-03-01T12:00:00+00:00)") from None
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def unit_folder(row: IndexRow) -> Path:
    """The folder a row's unit was filed in."""
    return Path(row.out) / row.path


class RecordIndex:
    """``out``: the results directory (its ``index.sqlite``; with ``database`` the directory this line files
    into, if any). ``database``: the plant database's URL; ``line``: only that line's rows (None: every line's).
    ``writer``/``migrate``: see ``services.results.database.Backend.open_index``."""

    def __init__(self, out: Path | None, database: str | None = None, line: str | None = None, *,
                 writer: bool = False, migrate: bool = False) -> None:
        self._out = out.resolve() if out is not None else None
        self.database = database
        self.line = line
        self._lock = threading.Lock()  # the index connection and `closed`
        self.closed = False
        self.db = backend(database).open_index(out, line, writer, migrate)
        self.index_version = self.db.version
        self.where = self.db.where

    def _locked(self, work: Callable[[], T], closed: str = "the results store is closed") -> T:
        with self._lock:
            if self.closed:
                raise StoreClosedError(closed)
            return work()

    def snapshot(self) -> tuple[builtins.list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
        """The chained rows and every kept digest, read together (``verify``); refused on an index of the format
        before chained rows, naming how to migrate it."""
        if self.index_version < INDEX_VERSION:
            raise DataError(f"the index {self.where} is format {self.index_version}, from before its rows were "
                            "chained: start the results service on it once, or run `linecal results migrate --out "
                            f"{self._out}`, which chains its rows, then verify again")
        try:
            return self._locked(self.db.snapshot)
        except DatabaseError as exc:
            raise DataError(str(exc)) from exc

    def list(self, serial: str | None = None, line: str | None = None) -> builtins.list[IndexRow]:
        """The rows (of one unit; of units tested on one line), by the text of ``ended_at``."""
        rows = self._locked(lambda: self.db.rows(serial))
        return rows if line is None else [r for r in rows if r.line == line]

    def passed(self, serials: builtins.list[str]) -> set[str]:
        """Which of ``serials`` have a PASS on file: one query for them all (at most ``MAX_QUERY_SERIALS``)."""
        if len(serials) > MAX_QUERY_SERIALS:
            raise DataError(f"{len(serials)} serials in one look-up; expected at most {MAX_QUERY_SERIALS}")
        if not serials:
            return set()
        return self._locked(lambda: self.db.passed(serials))

    def latest(self, serial: str) -> CalibrationRecord | None:
        found = self.latest_file(serial)
        return None if found is None else found[0]

    def latest_file(self, serial: str, line: str | None = None) -> tuple[CalibrationRecord, Path] | None:
        """The unit's latest record (of those tested on ``line``) and the path of its ``calibration.json``."""
        check_serial(serial)
        rows = self.list(serial, line)
        if not rows:
            return None
        row = rows[-1]
        path = unit_folder(row) / RECORD_FILE
        if not path.is_file():  # never an older record in its place: the latest one is what the unit carries
            raise DataError(f"the index names run {row.run_id} of unit {serial} at {path}{_elsewhere(row)}, but "
                            "that file is missing; run `linecal results verify` on the results directory and file "
                            "the unit again")
        return self._read(row)

    def _read(self, row: IndexRow) -> tuple[CalibrationRecord, Path]:
        path = unit_folder(row) / RECORD_FILE
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DataError(f"the index names {path}{_elsewhere(row)} but it cannot be read: {exc.strerror}") from exc
        return load_record(text), path

    def runs(self, serial: str, line: str | None = None) -> builtins.list[IndexRow]:
        """Every run of a unit in the index (tested on ``line``), oldest first by the time its calibration ended
        (``ended_at``, compared as instants: records with different UTC offsets sort right)."""
        check_serial(serial)
        return sorted(self.list(serial, line), key=lambda r: (record_time(r.ended_at, r.path), r.run_id))

    def at_file(self, serial: str, when: datetime, line: str | None = None) -> tuple[CalibrationRecord, Path] | None:
        """The calibration in force at ``when``: the latest whose run ended at or before it; ``None`` when the
        unit had none yet. A naive ``when`` is UTC."""
        when = when if when.tzinfo is not None else when.replace(tzinfo=UTC)
        earlier = [r for r in self.runs(serial, line) if record_time(r.ended_at, r.path) <= when]
        return None if not earlier else self._read(earlier[-1])

    def run_file(self, serial: str, run_id: str, line: str | None = None) -> tuple[CalibrationRecord, Path] | None:
        """One run's record of a unit, ``None`` if that run is not in the index."""
        check_serial(serial)
        check_run_id(run_id)
        rows = [r for r in self.list(serial, line) if r.run_id == run_id]
        return None if not rows else self._read(rows[0])

    def history(self, serial: str, line: str | None = None) -> builtins.list[HistoryEntry]:
        """Every run of the unit (tested on ``line``), oldest first, with its failed checks read from its record (a
        record that cannot be read is listed with the reason, not skipped)."""
        out: builtins.list[HistoryEntry] = []
        for row in self.runs(serial, line):
            try:
                record, _ = self._read(row)
            except LinecalError as exc:
                out.append(HistoryEntry(row, (), str(exc)))
                continue
            out.append(HistoryEntry(row, tuple(record.failed_checks())))
        return out

    def close(self) -> None:
        with self._lock:
            if not self.closed:
                self.closed = True
                self.db.close()

    def __enter__(self) -> RecordIndex:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _elsewhere(row: IndexRow) -> str:
    """Where a row's folder is when that is another host (its files are read there, or where it is mounted)."""
    return f" on host {row.host}" if row.host and row.host != this_host() else ""
