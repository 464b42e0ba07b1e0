"""Small disks and read-only directories for the faults of the results directory (root and mount needed:
CI runs as root; elsewhere the tests that need them skip, saying why)."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


def _mount(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["mount", *args], capture_output=True, text=True, check=False)


@contextmanager
def tmpfs(where: Path, size_bytes: int) -> Iterator[Path]:
    """A tmpfs of ``size_bytes`` at ``where`` (created), unmounted at the end with whatever is mounted on it."""
    where.mkdir(parents=True, exist_ok=True)
    done = _mount("-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(where))
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs at {where.name} (root and mount(8) needed): {done.stderr.strip()}")
    try:
        yield where
    finally:
        unmount_all(where)


def unmount_all(where: Path) -> None:
    """Unmount everything mounted at or under ``where``, innermost first."""
    mounts = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
    for m in sorted((m for m in mounts if m == str(where) or m.startswith(f"{where}/")), key=len, reverse=True):
        subprocess.run(["umount", "-l", m], check=False, capture_output=True)


def make_read_only(where: Path) -> None:
    """Mount ``where`` over itself read-only (files already open for writing keep the old mount: a remount
    of the whole tmpfs would be refused while the index is open)."""
    for args in (("--bind", str(where), str(where)), ("-o", "remount,bind,ro", str(where))):
        done = _mount(*args)
        if done.returncode != 0:
            pytest.skip(f"cannot make {where.name} read-only with a bind mount: {done.stderr.strip()}")


def make_writable(where: Path) -> None:
    """Undo ``make_read_only``: remove the read-only bind mount on top of ``where``."""
    subprocess.run(["umount", str(where)], check=True, capture_output=True)


def fill(disk: Path) -> Path:
    """Write a file taking every byte the disk has left; remove it to free the space again."""
    path = disk / "fill"
    with open(path, "wb", buffering=0) as f:  # unbuffered: nothing is left to flush, and fail, at its close
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    return path
