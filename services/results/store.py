"""Calibration records on disk: ``<out>/<unit serial>/<run id>/`` with ``calibration.json``, the datasets
and plots, and the results index for look-ups: ``index.sqlite`` in ``out``, or the plant database
(``database``, ``services.results.database``), which says which line filed each unit and where its folder is.

A unit's directory is written complete or not at all: every file goes into a hidden temporary directory
beside it, each is fsynced, then the directory is renamed into place. A run stored twice is recognised
and not written again. Serials and run ids follow ``shared.serials`` (single plain names), so nothing
escapes ``out``. The index's rows are chained by hash and hold the digests of the files filed with them
(``services.results.index``); ``verify`` compares the files with them, ``services.results.integrity`` checks
the chain and the signatures too.

A record is acknowledged only once its folder is on disk and its row in the index. When the index cannot take
the row (a full disk, a database that does not answer), the record is not acknowledged: the solver keeps it and
sends it again, and the folder already on disk is indexed then, from its files. A writer whose database does
not answer at start starts all the same: its records wait the same way until the database is back.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path

from services.results.backends import IndexPlace
from services.results.database import DatabaseError, IndexRow
from services.results.index import Filing
from services.results.integrity import FileAudit, FileProblem, audit_files, recorded, sha256_hex
from services.results.reader import (
    MAX_QUERY_SERIALS,
    HistoryEntry,
    RecordIndex,
    StoreClosedError,
    record_time,
)
from services.results.sqlite_backend import INDEX_FILE
from services.results.unit_folder import (
    PLOT_FILE_MODE,
    PLOTS_PENDING,
    RECORD_FILE,
    UNIT_DIR_MODE,
    UnitFolder,
)
from shared.atomic import PROBE_PREFIX, fsync_dir, probe_writable
from shared.errors import DataError, LinecalError
from shared.records import CalibrationRecord

log = logging.getLogger("linecal.results")

__all__ = ["INDEX_FILE", "MAX_QUERY_SERIALS", "PLOTS_PENDING", "PLOT_FILE_MODE", "RECORD_FILE", "FileAudit",
           "FileProblem", "HistoryEntry", "IndexRow", "ResultStore", "StoreClosedError", "draw_plots",
           "record_time", "sha256_hex"]

#: Errors of the disk that may pass without anyone touching the service (space freed): the store goes on.
_TRANSIENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EINTR, errno.EAGAIN, errno.EIO})


class StoreWriteError(LinecalError):
    """A record could not be written for a reason of the disk or the index, not of the record: it was not
    acknowledged, so the sender keeps it and retries. ``fatal``: the store cannot go on by itself (the
    directory is read-only or not writable, the index is damaged, the database refuses this service); the
    service exits so that it is fixed and started again."""

    def __init__(self, message: str, fatal: bool) -> None:
        super().__init__(message)
        self.fatal = fatal


def is_transient(exc: BaseException) -> bool:
    """Whether a failed write may pass without anyone touching the service: a full disk, not a read-only one;
    a database that does not answer, not one that refuses the service."""
    if isinstance(exc, OSError):
        return exc.errno in _TRANSIENT_ERRNOS
    return isinstance(exc, DatabaseError) and exc.transient


def write_error(what: str, exc: OSError) -> StoreWriteError:
    """The ``StoreWriteError`` for a failed write of ``what``: transient for a full disk, fatal otherwise."""
    fatal = not is_transient(exc)
    fix = ("make the results directory writable by the service's user (or give another `out`) and start the "
           "service again" if fatal else "free space on the results disk; the record is sent again")
    return StoreWriteError(f"{what} failed: {exc.strerror or exc}; {fix}", fatal)


class ResultStore(RecordIndex):
    """``create=False`` opens an existing results directory only (look-ups: a mistyped path is an error, not
    a new empty directory); ``create=True`` (filing) also refuses a directory it cannot write. ``migrate``
    (default: ``create``, the service's one writer) chains an index of the format before chained rows
    (``services.results.index``), or brings the plant database's schema to this linecal's. With ``database``
    the rows are ``line``'s (the results service's line) in that database."""

    def __init__(self, out: Path, create: bool = True, migrate: bool | None = None, *, database: str | None = None,
                 line: str | None = None) -> None:
        self.out = out.resolve()
        if create:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DataError(f"cannot create the results directory {out}: {exc.strerror}; create it writable "
                                "by the service's user, or give another `out` (deploy/results.toml)") from exc
            self.check_writable()  # a store that files must be able to: refused here, not at the first record
        self._write_lock = threading.Lock()  # one unit directory written at a time
        #: Why the index could not take the last row ("" once it does): its records wait, sent again.
        self.index_problem = ""
        super().__init__(out, database, line, writer=create, migrate=create if migrate is None else migrate)
        self.place = IndexPlace(self.out, database, line or "")
        if create:
            self._connect()

    def _connect(self) -> None:
        """Reach the index now: a database that refuses this service is an error at start (said in one line); one
        that does not answer is not: the records wait, sent again, until it does (said in the log)."""
        try:
            self.db.connect()
        except DatabaseError as exc:
            if not exc.transient:
                self.db.close()
                raise DataError(str(exc)) from exc
            self.index_problem = str(exc)
            log.warning("%s; the results service starts all the same: its records wait (the solver sends them "
                        "again) until the database answers", exc)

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
        filing = Filing(record.unit_serial, record.run_id, record.station, record.line, record.verdict.value,
                        record.ended_at, str(path.relative_to(self.out)), datetime.now(UTC).isoformat())
        with self._lock:
            if self.closed:
                raise StoreClosedError("the results store is closing; send the record again")
            try:  # one transaction: the row and its digests, or neither
                self.db.file(filing, digests)
            except DatabaseError as exc:
                self.index_problem = str(exc)
                raise StoreWriteError(f"indexing unit {record.unit_serial} run {record.run_id} failed: {exc}",
                                      fatal=not exc.transient) from exc
            self.index_problem = ""

    def verify(self) -> FileAudit:
        """Compare every indexed unit's files with the digests kept when they were filed; also report unit
        directories the index does not know (their files are ``added``). ``services.results.integrity`` checks
        the chain and the signatures besides."""
        rows, kept = self.snapshot()
        return audit_files(self.out, rows, kept)

    def close(self) -> None:
        with self._write_lock:
            super().close()

    def __enter__(self) -> ResultStore:
        return self


def draw_plots(unit_dir: Path, accel_field: float, mag_field: float, place: IndexPlace | None = None) -> int:
    """Draw a stored unit's plots from its own files, write each atomically, then remove the pending mark.
    Runs in a plot worker process; returns the number of plots. ``place``: the index the plots' digests join
    (default: the ``index.sqlite`` of the unit's results directory, if there is one)."""
    folder = UnitFolder(unit_dir)
    record = folder.record()
    pngs = folder.draw(accel_field, mag_field)
    # the plots are filed too: their digests join the unit's (this worker has its own index connection); an
    # index that cannot take them leaves the mark, and the plots are drawn again later
    if place is None:
        place = IndexPlace(unit_dir.parent.parent, None, "")
    if place.database is not None or (place.out / INDEX_FILE).is_file():
        place.add_digests(record.unit_serial, record.run_id, {name: sha256_hex(data) for name, data in pngs.items()})
    folder.drawn()
    return len(pngs)
