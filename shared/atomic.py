"""Writes that never leave a half file: temporary file in the same directory, fsync, rename."""

from __future__ import annotations

import os
import tempfile
from contextlib import suppress
from pathlib import Path

#: The mode of a written file before the umask: readable by the line's other users, as ``open`` makes it.
FILE_MODE = 0o644


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` would set it for every thread a moment)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


#: Every temporary file of an atomic write ends so, beside its final name: what a killed writer left is found by it.
TEMP_SUFFIX = ".tmp"
#: The probe file ``probe_writable`` writes and removes; one left by a killed process is found by this prefix.
PROBE_PREFIX = ".write-probe-"


def fsync_dir(path: Path) -> None:
    """Make a file made, renamed or removed in ``path`` survive a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def probe_writable(folder: Path) -> None:
    """Make ``folder`` and write, fsync and remove a probe file in it: a service must not start on a folder
    it cannot write (read-only mount, wrong owner), where every write would fail later. ``OSError`` if not."""
    probe = folder / f"{PROBE_PREFIX}{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as f:
            f.write(b"linecal")
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError:
        with suppress(OSError):
            probe.unlink()
        raise


def write_bytes_atomic(path: Path, data: bytes, mode: int = FILE_MODE) -> None:
    """Write ``data`` to ``path`` whole or not at all; the file is ``mode`` less the umask (mkstemp's
    temporary file would be 0600, unreadable by the line's other users)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode & ~_umask())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)  # the rename itself survives a power cut


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))
