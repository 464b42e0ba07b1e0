"""Waiting on the line without sleeping: on its report queue and on conditions with a deadline."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import zenoh

from linecal.inprocess import InProcessLine
from shared.records import CalibrationRecord, SensorCalibration, load_record
from shared.wire.results import RunReport
from stations.runner import Station


def reports(line: InProcessLine, n: int, timeout_s: float = 60.0) -> dict[str, RunReport]:
    """The first report on the run of each of ``n`` stations."""
    out: dict[str, RunReport] = {}
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        rep = line.monitor.reports.get(timeout=max(0.01, deadline - time.monotonic()))
        out.setdefault(rep.station, rep)  # the first: `fitted` (or `failed`); the final word follows it
    return out


def acked(line: InProcessLine, n: int, timeout_s: float = 60.0) -> None:
    """Wait until the results service acknowledged ``n`` records and none is pending."""
    d = line.solver.delivery
    assert d.wait_until(lambda: d.counters["acked"] >= n and d.pending == 0, timeout_s), d.counters


def records(out: Path) -> list[CalibrationRecord]:
    return [load_record(p.read_text()) for p in sorted(out.glob("*/*/calibration.json"))]


def assert_matches_truth(line: InProcessLine, record: CalibrationRecord, rtol: float = 2e-3,
                         gyro_rtol: float = 1e-3) -> None:
    """Gains within ``rtol`` of the simulator's truth, the gyro's within ``gyro_rtol`` (eq. 7 with the angle
    the gimbal really turned: its servos turn 180 +- up to 0.38 deg); a full model's cross-axis terms
    within 5 of their stated uncertainty."""
    world = line.stations[record.station].world
    assert world is not None
    truth = world.truth[record.slot]
    for kind in ("accel", "mag", "gyro"):
        cal = getattr(record, kind)
        assert isinstance(cal, SensorCalibration), getattr(cal, "reason", "")
        true = getattr(truth, kind).K
        np.testing.assert_allclose(np.array(cal.gain_diagonal(), dtype=float), np.diag(true),
                                   rtol=gyro_rtol if kind == "gyro" else rtol,
                                   err_msg=f"{record.unit_serial} {kind}")
        if np.ndim(cal.gain) == 2:  # the full model: its cross-axis terms within 5 of their stated u
            u = np.array(cal.quality.gain_std, dtype=float)
            assert np.all(np.abs(np.array(cal.gain, dtype=float) - true) <= 5 * u), f"{record.unit_serial} {kind}"


def unit_dirs(out: Path) -> list[Path]:
    return sorted(p.parent for p in out.glob("*/*/calibration.json"))


def read_json(path: Path) -> dict[str, object]:
    doc: dict[str, object] = json.loads(path.read_text())
    return doc


def matched_publisher(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> zenoh.Publisher:
    """A publisher on ``key`` once a subscriber is known to match it: a session just opened learns the
    line's subscriptions a moment later (longer on a busy machine), and a put before that reaches nobody."""
    pub = session.declare_publisher(key)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
    try:
        # the stubs type the status as bool; at run time it is a MatchingStatus
        if not cast(Any, pub.matching_status).matching:
            assert matched.wait(timeout_s), f"no subscriber matches {key} within {timeout_s} s"
    finally:
        listener.undeclare()
    return pub


def crash_after(station: Station, segments: int, then: Callable[[], None]) -> threading.Event:
    """Call ``then`` in the station's thread once it published ``segments`` segments of its run."""
    real = station.agent.capture.segment
    done = threading.Event()
    count = 0

    def segment(*args: Any, **kwargs: Any) -> None:
        nonlocal count
        real(*args, **kwargs)
        count += 1
        if count == segments:
            then()
            done.set()

    station.agent.capture.segment = segment  # type: ignore[method-assign]
    return done
