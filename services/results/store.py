"""Calibration records on disk: ``<out>/<unit serial>/<run id>/`` with ``calibration.json``, the datasets
and plots, and a SQLite index for look-ups.

A unit's directory is written complete or not at all: every file goes into a hidden temporary directory
beside it, each is fsynced, then the directory is renamed into place. A run stored twice is recognised
and not written again. Serials and run ids follow ``shared.serials`` (single plain names), so nothing
escapes ``out``. Look-ups never wait for a write's fsyncs: the index has its own lock. The index's rows are
chained by hash and hold the digests of the files filed with them (``services.results.index``); ``verify``
compares the files with them, ``services.results.integrity`` checks the chain and the signatures too.
"""

from __future__ import annotations

import builtins
import errno
import logging
import os
import shutil
import sqlite3
import tempfile
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from services.results.index import (
    FILES_TABLE,
    INDEX_VERSION,
    ChainedRow,
    append_row,
    chained_rows,
    insert_digests,
    kept_digests,
    open_index,
)
from services.results.integrity import FileAudit, FileProblem, audit_files, recorded, sha256_hex
from services.results.unit_folder import (
    PLOT_FILE_MODE,
    PLOTS_PENDING,
    RECORD_FILE,
    UNIT_DIR_MODE,
    UnitFolder,
)
from shared.atomic import PROBE_PREFIX, fsync_dir, probe_writable
from shared.errors import DataError, LinecalError
from shared.records import CalibrationRecord, load_record
from shared.serials import check_run_id, check_serial

log = logging.getLogger("linecal.results")

__all__ = ["INDEX_FILE", "PLOTS_PENDING", "PLOT_FILE_MODE", "RECORD_FILE", "UNIT_DIR_MODE", "FileAudit",
           "FileProblem", "ResultStore", "draw_plots", "sha256_hex"]

INDEX_FILE = "index.sqlite"
#: Serials one ``passed`` look-up takes (SQLite's bound parameters are limited; a batch has at most 64 slots).
MAX_QUERY_SERIALS = 256
#: Errors of the disk that may pass without anyone touching the service (space freed): the store goes on.
_TRANSIENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EINTR, errno.EAGAIN, errno.EIO})


class StoreClosedError(LinecalError):
    """The store is shutting down: the request is not answered, so the sender retries elsewhere or later."""


class StoreWriteError(LinecalError):
    """A record could not be written for a reason of the disk or the index, not of the record: it was not
    acknowledged, so the sender keeps it and retries. ``fatal``: the store cannot go on by itself (the
    directory is read-only or not writable, the index is damaged); the service exits so that it is fixed
    and started again."""

    def __init__(self, message: str, fatal: bool) -> None:
        super().__init__(message)
        self.fatal = fatal


def is_transient(exc: BaseException) -> bool:
    """Whether a failed write may pass without anyone touching the service: a full disk, not a read-only one."""
    if isinstance(exc, OSError):
        return exc.errno in _TRANSIENT_ERRNOS
    return isinstance(exc, sqlite3.Error) and "full" in str(exc)  # sqlite: "database or disk is full" (ENOSPC)


def write_error(what: str, exc: OSError | sqlite3.Error) -> StoreWriteError:
    """The ``StoreWriteError`` for a failed write of ``what``: transient for a full disk, fatal otherwise."""
    fatal = not is_transient(exc)
    reason = (exc.strerror or str(exc)) if isinstance(exc, OSError) else str(exc)
    fix = ("make the results directory writable by the service's user (or give another `out`) and start the "
           "service again" if fatal else "free space on the results disk; the record is sent again")
    return StoreWriteError(f"{what} failed: {reason}; {fix}", fatal)


@dataclass(frozen=True)
class IndexRow:
    unit_serial: str
    run_id: str
    station: str
    line: str
    verdict: str
    ended_at: str
    path: str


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


class ResultStore:
    """``create=False`` opens an existing results directory only (look-ups: a mistyped path is an error, not
    a new empty directory); ``create=True`` (filing) also refuses a directory it cannot write. ``migrate``
    (default: ``create``, the service's one writer) chains an index of the format before chained rows
    (``services.results.index``)."""

    def __init__(self, out: Path, create: bool = True, migrate: bool | None = None) -> None:
        self.out = out.resolve()
        if not create and not (self.out / INDEX_FILE).is_file():
            what = "does not exist" if not self.out.exists() else f"holds no {INDEX_FILE}"
            raise DataError(f"{out} is not a results directory: it {what}. Give the results service's `out` "
                            "directory (deploy/results.toml), e.g. --out /var/lib/linecal/results")
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"cannot create the results directory {out}: {exc.strerror}; create it writable by "
                            "the service's user, or give another `out` (deploy/results.toml)") from exc
        if create:  # a store that files must be able to: refused here, not at the first record
            self.check_writable()
        self._lock = threading.Lock()  # the index connection and `closed`
        self._write_lock = threading.Lock()  # one unit directory written at a time
        self.closed = False
        try:
            # autocommit: every write is one explicit transaction (services.results.index)
            self._db = sqlite3.connect(self.out / INDEX_FILE, check_same_thread=False, timeout=30.0,
                                       isolation_level=None)
            self.index_version = open_index(self._db, str(self.out / INDEX_FILE),
                                            migrate=create if migrate is None else migrate)
        except sqlite3.Error as exc:
            raise DataError(f"cannot open the index {self.out / INDEX_FILE}: {exc}; the results directory must be "
                            "writable by the service's user and the index a linecal index") from exc

    def check_writable(self) -> None:
        """Write, fsync and remove a probe file in the results directory: a service must not start on a
        directory it cannot write (read-only mount, wrong owner), where every record would wait forever. A full
        disk is no reason not to start: its records wait, sent again, until there is space (said in the log)."""
        try:
            probe_writable(self.out)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                log.warning("the results directory %s is full (%s): records are filed once there is space again; "
                            "free space on the results disk", self.out, exc.strerror)
                return
            raise DataError(f"the results directory {self.out} is not writable: {exc.strerror}; make it writable "
                            "by the service's user, or give another `out` (deploy/results.toml)") from exc

    def sweep_temporaries(self) -> list[Path]:
        """Remove what a killed writer left: temporary unit directories (``<serial>/.<run id>.*``), atomic
        writes' temporary files (``.<name>.*.tmp``) and write probes. Only a store's single writer may call
        this (the service at start): it would remove another writer's work in progress."""
        found = [p for p in self.out.glob("*/.*") if p.is_dir()]
        found += [p for p in self.out.glob("*/*/.*.tmp") if p.is_file()]
        found += [p for p in self.out.glob(f"{PROBE_PREFIX}*") if p.is_file()]
        for p in found:
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        return sorted(found)

    def unit_dir(self, serial: str, run_id: str) -> Path:
        return UnitFolder.of(self.out, serial, run_id).path

    def store(self, record: CalibrationRecord, files: dict[str, bytes], plots_pending: bool = False
              ) -> tuple[bool, Path]:
        """Write the unit's directory; ``(False, path)`` when this run was already stored. ``plots_pending``
        marks the directory as waiting for its plots (``draw_plots`` adds them and removes the mark)."""
        final = self.unit_dir(record.unit_serial, record.run_id)
        for name in files:
            if "/" in name or name.startswith(".") or name == RECORD_FILE:
                raise DataError(f"file name {name!r} is not allowed in a unit directory")
        with self._write_lock:
            with self._lock:
                if self.closed:
                    raise StoreClosedError("the results store is closing; send the record again")
            if (final / RECORD_FILE).exists():
                # an index lost with a crash is rebuilt from the files; digests already kept stay as filed
                try:
                    on_disk = {p.name: sha256_hex(p.read_bytes()) for p in final.iterdir()
                               if p.is_file() and recorded(p.name)}
                except OSError as exc:
                    raise write_error(f"reading the stored unit {record.unit_serial} run {record.run_id}",
                                      exc) from exc
                self._index(record, final, on_disk)
                return False, final
            contents = {**files, RECORD_FILE: record.model_dump_json(indent=2).encode()}
            if plots_pending:
                contents[PLOTS_PENDING] = b""
            try:
                final.parent.mkdir(parents=True, exist_ok=True)
                tmp = Path(tempfile.mkdtemp(prefix=f".{record.run_id}.", dir=final.parent))
            except OSError as exc:
                raise write_error(f"writing unit {record.unit_serial} run {record.run_id}", exc) from exc
            try:
                for name, data in contents.items():
                    with open(tmp / name, "wb") as f:
                        f.write(data)
                        f.flush()
                        os.fsync(f.fileno())
                os.chmod(tmp, UNIT_DIR_MODE)
                os.rename(tmp, final)
            except BaseException as exc:
                shutil.rmtree(tmp, ignore_errors=True)
                if isinstance(exc, OSError):
                    raise write_error(f"writing unit {record.unit_serial} run {record.run_id}", exc) from exc
                raise
            try:
                fsync_dir(final.parent)
            except OSError as exc:
                raise write_error(f"writing unit {record.unit_serial} run {record.run_id}", exc) from exc
            # a failure from here on leaves the directory in place and unindexed: the retry indexes it
            self._index(record, final, {n: sha256_hex(d) for n, d in contents.items() if recorded(n)})
        return True, final

    def pending_plots(self) -> list[Path]:
        """Unit directories whose plots are still to be drawn (e.g. the service stopped first)."""
        return sorted(p.parent for p in self.out.glob(f"*/*/{PLOTS_PENDING}"))

    def _index(self, record: CalibrationRecord, path: Path, digests: dict[str, str]) -> None:
        with self._lock:
            if self.closed:
                raise StoreClosedError("the results store is closing; send the record again")
            try:  # one transaction: the row and its digests, or neither
                append_row(self._db, record.unit_serial, record.run_id, record.station, record.line,
                           record.verdict.value, record.ended_at, str(path.relative_to(self.out)),
                           datetime.now(UTC).isoformat(), digests)
            except sqlite3.Error as exc:
                raise write_error(f"indexing unit {record.unit_serial} run {record.run_id}", exc) from exc

    def snapshot(self) -> tuple[builtins.list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
        """The chained rows and every kept digest, read together (``verify``); refused on an index of the format
        before chained rows, naming how to migrate it."""
        with self._lock:
            if self.closed:
                raise StoreClosedError("the results store is closed")
            if self.index_version < INDEX_VERSION:
                raise DataError(f"the index {self.out / INDEX_FILE} is format {self.index_version}, from before its "
                                "rows were chained: start the results service on it once, or run `linecal results "
                                f"migrate --out {self.out}`, which chains its rows, then verify again")
            try:
                self._db.execute("BEGIN")  # one read transaction: rows and digests of the same moment
                try:
                    return chained_rows(self._db), kept_digests(self._db)
                finally:
                    self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                raise DataError(f"cannot read the index {self.out / INDEX_FILE}: {exc}") from exc

    def verify(self) -> FileAudit:
        """Compare every indexed unit's files with the digests kept when they were filed; also report unit
        directories the index does not know (their files are ``added``). ``services.results.integrity`` checks
        the chain and the signatures besides."""
        rows, kept = self.snapshot()
        return audit_files(self.out, rows, kept)

    def list(self, serial: str | None = None) -> list[IndexRow]:
        q = "SELECT unit_serial, run_id, station, line, verdict, ended_at, path FROM calibrations"
        args: tuple[str, ...] = ()
        if serial is not None:
            q += " WHERE unit_serial = ?"
            args = (serial,)
        with self._lock:
            if self.closed:
                raise StoreClosedError("the results store is closed")
            rows = self._db.execute(q + " ORDER BY ended_at, unit_serial", args).fetchall()
        return [IndexRow(*r) for r in rows]

    def passed(self, serials: builtins.list[str]) -> set[str]:
        """Which of ``serials`` have a PASS on file: one query for them all (at most ``MAX_QUERY_SERIALS``)."""
        if len(serials) > MAX_QUERY_SERIALS:
            raise DataError(f"{len(serials)} serials in one look-up; expected at most {MAX_QUERY_SERIALS}")
        if not serials:
            return set()
        marks = ", ".join("?" * len(serials))
        with self._lock:
            if self.closed:
                raise StoreClosedError("the results store is closed")
            rows = self._db.execute(f"SELECT DISTINCT unit_serial FROM calibrations WHERE verdict = 'PASS' AND "
                                    f"unit_serial IN ({marks})", serials).fetchall()
        return {r[0] for r in rows}

    def latest(self, serial: str) -> CalibrationRecord | None:
        found = self.latest_file(serial)
        return None if found is None else found[0]

    def latest_file(self, serial: str) -> tuple[CalibrationRecord, Path] | None:
        """The unit's latest record and the path of its ``calibration.json``."""
        check_serial(serial)
        rows = self.list(serial)
        if not rows:
            return None
        row = rows[-1]
        path = self.out / row.path / RECORD_FILE
        if not path.is_file():  # never an older record in its place: the latest one is what the unit carries
            raise DataError(f"the index names run {row.run_id} of unit {serial} at {path}, but that file is "
                            "missing; run `linecal results verify` on the results directory and file the unit "
                            "again")
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DataError(f"the index names {path} but it cannot be read: {exc.strerror}") from exc
        return load_record(text), path

    # -- look-ups by date and history (read only) -------------------------------------------------------
    def _read(self, row: IndexRow) -> tuple[CalibrationRecord, Path]:
        path = self.out / row.path / RECORD_FILE
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DataError(f"the index names {path} but it cannot be read: {exc.strerror}") from exc
        return load_record(text), path

    def runs(self, serial: str) -> builtins.list[IndexRow]:
        """Every run of a unit in the index, oldest first by the time its calibration ended (``ended_at``,
        compared as instants: records with different UTC offsets sort right)."""
        check_serial(serial)
        return sorted(self.list(serial), key=lambda r: (record_time(r.ended_at, r.path), r.run_id))

    def at_file(self, serial: str, when: datetime) -> tuple[CalibrationRecord, Path] | None:
        """The calibration in force at ``when``: the latest whose run ended at or before it; ``None`` when the
        unit had none yet. A naive ``when`` is UTC."""
        when = when if when.tzinfo is not None else when.replace(tzinfo=UTC)
        earlier = [r for r in self.runs(serial) if record_time(r.ended_at, r.path) <= when]
        return None if not earlier else self._read(earlier[-1])

    def run_file(self, serial: str, run_id: str) -> tuple[CalibrationRecord, Path] | None:
        """One run's record of a unit, ``None`` if that run is not in the index."""
        check_serial(serial)
        check_run_id(run_id)
        rows = [r for r in self.list(serial) if r.run_id == run_id]
        return None if not rows else self._read(rows[0])

    def history(self, serial: str) -> builtins.list[HistoryEntry]:
        """Every run of the unit, oldest first, with its failed checks read from its record (a record that
        cannot be read is listed with the reason, not skipped)."""
        out: builtins.list[HistoryEntry] = []
        for row in self.runs(serial):
            try:
                record, _ = self._read(row)
            except LinecalError as exc:
                out.append(HistoryEntry(row, (), str(exc)))
                continue
            out.append(HistoryEntry(row, tuple(record.failed_checks())))
        return out

    def close(self) -> None:
        with self._write_lock, self._lock:
            if not self.closed:
                self.closed = True
                self._db.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def draw_plots(unit_dir: Path, accel_field: float, mag_field: float) -> int:
    """Draw a stored unit's plots from its own files, write each atomically, then remove the pending mark.
    Runs in a plot worker process; returns the number of plots."""
    folder = UnitFolder(unit_dir)
    record = folder.record()
    pngs = folder.draw(accel_field, mag_field)
    # the plots are filed too: their digests join the unit's (this worker has its own index connection)
    index = unit_dir.parent.parent / INDEX_FILE
    if index.is_file():
        db = sqlite3.connect(index, timeout=30.0)
        try:
            with db:
                db.execute(FILES_TABLE)
                insert_digests(db, record.unit_serial, record.run_id,
                                {name: sha256_hex(data) for name, data in pngs.items()})
        finally:
            db.close()
    folder.drawn()
    return len(pngs)
