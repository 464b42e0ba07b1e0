"""The results service's plots on a bad day: plots that a full disk refused are drawn once there is space
again."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from services.results.service import ResultsConfig, ResultsService
from services.results.store import PLOTS_PENDING, ResultStore
from tests.faults.mounts import fill, tmpfs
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
        small_disk: Path, client: Callable[[], zenoh.Session]) -> None:
    out = small_disk / "out"
    store = ResultStore(out)
    req = store_request("U1")
    _, unit = store.store(req.record, {k: v.encode() for k, v in req.files.items()}, plots_pending=True)
    store.close()
    filled = fill(small_disk)  # the record is filed, its plots have no room ...
    os.truncate(filled, filled.stat().st_size - ROOM_BYTES)  # ... but the service's start-up probe has
    service = ResultsService(client(), ResultsConfig(line="l", out=out, plots=True, plot_processes=1,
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
