"""The results service's plots on a bad day: plots that a full disk refused are drawn once there is space again,
and the plot worker processes never outlive the service (a ``kill -9`` of it included)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import suppress
from pathlib import Path

import pytest
import zenoh

from services.results.service import ResultsService
from services.results.store import PLOTS_PENDING
from tests.faults.mounts import fill, tmpfs
from tests.record_db import RecordDb
from tests.services.results.units import store_request

#: Room for the index and one unit's record and datasets (about 100 KiB), not for much more.
TMPFS_BYTES = 1024 * 1024
#: Left free on the full disk: the service's start-up probe fits, no plot does (each is tens of KiB).
ROOM_BYTES = 16 * 1024
PLOTS = ["accel.png", "gyroX.png", "gyroY.png", "gyroZ.png", "mag.png"]


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with tmpfs(tmp_path / "disk", TMPFS_BYTES) as disk:
        yield disk


def test_plots_a_full_disk_refused_are_drawn_once_there_is_space_again(
        record_db: RecordDb, small_disk: Path, client: Callable[[], zenoh.Session]) -> None:
    out = small_disk / "out"
    store = record_db.store(out)
    req = store_request("U1")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()}, plots_pending=True)
    store.close()
    filled = fill(small_disk)  # the record is filed, its plots have no room ...
    os.truncate(filled, filled.stat().st_size - ROOM_BYTES)  # ... but the service's start-up probe has
    service = ResultsService(client(), record_db.config(line="l", out=out, plots=True, plot_processes=1,
                                                     plot_retry_s=0.2))
    try:
        assert service.wait_plots(60, space_ok=True)  # tried, and waiting for space
        assert (unit / PLOTS_PENDING).exists() and not list(unit.glob("*.png"))
        assert service.counters["plots_waiting_space"] >= 1 and service.counters["plot_errors"] == 0
        filled.unlink()
        assert service.wait_plots(60)
        assert sorted(p.name for p in unit.glob("*.png")) == PLOTS
        assert not (unit / PLOTS_PENDING).exists() and not list(unit.glob(".*.tmp"))
        assert service.counters["units_plotted"] == 1
    finally:
        service.close()


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # gone meanwhile
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="needs os.pidfd_open (Linux 5.3+)")
def test_the_plot_workers_die_with_a_killed_service(tmp_path: Path, router: str) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "linecal", "results", "--out", str(tmp_path / "out"),
                             "--connect", router], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "results service ready" in line:
                break
        else:
            pytest.fail(f"the results service ended before it was ready (exit {proc.wait()})")
        children = _children(proc.pid)
        assert children, "the service started no plot workers"
        # a pidfd names one process, whatever number it had: it is readable once that process has ended
        pidfds = [os.pidfd_open(pid) for pid in children]
        try:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            alive = list(pidfds)
            while alive:
                ended, _, _ = select.select(alive, [], [], 30)
                if not ended:
                    break
                alive = [fd for fd in alive if fd not in ended]
            assert not alive, f"{len(alive)} of the service's {len(children)} child process(es) outlived it"
        finally:
            for fd in pidfds:
                with suppress(ProcessLookupError):
                    signal.pidfd_send_signal(fd, signal.SIGKILL)  # none left behind for the next test
                os.close(fd)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
