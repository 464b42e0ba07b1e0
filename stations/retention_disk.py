"""The station's retained runs on disk: one file per run, ``<retention dir>/<station>/<run id>.run``, in the
format of ``stations.retention_format``. A run's file is made whole or not at all (a temporary name, its
header written and fsynced, then renamed), and then only appended to, each record written, flushed and
fsynced before the message goes on the bus; so a station killed at any moment leaves at most a torn last
record, which the next start cuts off, saying so.
"""

from __future__ import annotations

import logging
import os
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from shared.atomic import PROBE_PREFIX, TEMP_SUFFIX, fsync_dir, probe_writable, write_bytes_atomic
from shared.errors import ConfigError, DataError
from shared.serials import check_run_id
from stations.retention_format import Header, RecordKind, decode_file, encode_header, encode_record

log = logging.getLogger("linecal.station")

RUN_SUFFIX = ".run"
#: A run's file holds the station's samples: for the station's user alone.
_RUN_FILE_MODE = 0o600


class RunFile:
    """One run's file, open for appending."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f: BinaryIO | None = open(path, "ab")  # noqa: SIM115 (held open for the run's appends)

    @classmethod
    def create(cls, folder: Path, station: str, run_id: str, order: int) -> RunFile:
        """A new run's file with its header, made whole under a temporary name and renamed into place."""
        path = folder / f"{check_run_id(run_id)}{RUN_SUFFIX}"
        write_bytes_atomic(path, encode_header(station, run_id, order), mode=_RUN_FILE_MODE)
        return cls(path)

    def append(self, kind: RecordKind, payload: bytes) -> None:
        """One record, on disk when this returns (``OSError`` if it could not be written)."""
        if self._f is None:
            raise OSError(f"{self.path} is closed")
        self._f.write(encode_record(kind, payload))
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            with suppress(OSError):  # a write that failed before left the buffer unflushable: the file goes anyway
                self._f.close()
            self._f = None

    def remove(self) -> None:
        """The run is not kept any more: its file goes."""
        self.close()
        self.path.unlink(missing_ok=True)
        fsync_dir(self.path.parent)


@dataclass
class LoadedRun:
    """A run file found at start: its header, its whole records in order, and the file for further appends."""

    header: Header
    records: list[tuple[RecordKind, bytes]]
    file: RunFile


def station_folder(retention_dir: Path, station: str) -> Path:
    """Where a station keeps its runs: a folder of its own, so that stations sharing a state directory (a
    test bench, a PC with two gimbals) never read each other's runs. Made here, and checked writable."""
    folder = retention_dir / station
    try:
        probe_writable(folder)
    except OSError as exc:
        raise ConfigError(f"the station's retention folder {folder} is not writable: {exc.strerror}; make it "
                          "writable by the station's user, or give another [retention] dir (or --state-dir)") from exc
    return folder


def _cut(path: Path, end: int) -> None:
    """Truncate ``path`` to its first ``end`` bytes, durably."""
    os.truncate(path, end)
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load_folder(folder: Path, station: str) -> list[LoadedRun]:
    """Every run file of the station's folder, oldest first, torn tails cut off (each cut logged). A file of
    another format, version, station or run is refused (``DataError``), never cut."""
    for tmp in sorted(folder.glob(f".*{TEMP_SUFFIX}")) + sorted(folder.glob(f"{PROBE_PREFIX}*")):
        log.warning("removing %s: left by the station stopped while it made it (it holds no message)", tmp)
        tmp.unlink(missing_ok=True)
    runs: list[LoadedRun] = []
    for path in sorted(folder.glob(f"*{RUN_SUFFIX}")):
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise DataError(f"cannot read the retained run {path}: {exc.strerror}") from exc
        decoded = decode_file(data, str(path))
        if decoded.header is None:  # no whole header: no message was ever kept in it
            log.warning("removing %s: it holds no whole header (%s)", path, decoded.torn)
            path.unlink(missing_ok=True)
            continue
        head = decoded.header
        if head.station != station or f"{head.run_id}{RUN_SUFFIX}" != path.name:
            raise DataError(f"{path} holds run {head.run_id!r} of station {head.station!r}, not a run of station "
                            f"{station!r} under its own name; move it out of {folder}")
        if decoded.torn:
            log.warning("run %s: cut the torn tail of its retained file %s (%d bytes after byte %d: %s), written "
                        "when the station stopped; the run keeps its %d whole records", head.run_id, path,
                        len(data) - decoded.end, decoded.end, decoded.torn, len(decoded.records))
        try:
            if decoded.torn:
                _cut(path, decoded.end)
            runs.append(LoadedRun(head, decoded.records, RunFile(path)))
        except OSError as exc:
            raise DataError(f"cannot open the retained run {path} for writing: {exc.strerror}; the station's "
                            "retention folder must be writable by the station's user") from exc
    return sorted(runs, key=lambda r: r.header.order)
