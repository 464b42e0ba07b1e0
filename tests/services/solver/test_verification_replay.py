"""A solver that (re)starts after a station ran a routine with a verification phase: it fetches the run from
the station's retention, RunVerified included (it comes after RunCompleted), fits it again and files the
records with their verification."""

from __future__ import annotations

import queue
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from services.results.service import ResultsConfig, ResultsService
from services.solver.fitting import BatchFitter, FitSettings
from services.solver.service import SolverConfig, SolverService
from shared.kinematics import sensor_to_world
from shared.records import Verdict, load_record
from shared.wire.keys import LineKeys
from shared.wire.messages import (
    Pose,
    RunCompleted,
    RunStarted,
    RunVerified,
    Segment,
    SegmentKind,
    SlotInfo,
    SlotRange,
)
from shared.wire.results import RunReport
from shared.wire.samples import SampleBlockHeader
from stations.link import StationLink
from stations.routine import DEFAULT_VERIFY_POSES_DEG
from tests.services.calibration.test_verification import FIELD, RATE_HZ, TRUE_B, TRUE_K, _slot

LINE = "vr"
STATION = "g7"
RUN = "g7-run-1"
DWELL, STILL, TURN = 32, 64, 512  # samples


def _counts(rng: np.random.Generator, R: np.ndarray, rate_dps: np.ndarray) -> np.ndarray:
    """One sample's raw counts (ax ay az gx gy gz mx my mz) at orientation R (sensor -> world)."""
    c = {"accel": R.T @ np.array([0.0, 0.0, 9.81]), "gyro": rate_dps, "mag": R.T @ FIELD}
    raw = [np.linalg.solve(TRUE_K[n], c[n] + TRUE_B[n]) for n in ("accel", "gyro", "mag")]
    return np.concatenate(raw) + rng.normal(scale=[3, 3, 3, 2, 2, 2, 1, 1, 1])


def _run_messages(pub: StationLink, verified: bool = True) -> None:
    """The report's grid (45 poses) and three 180 deg rotations, made through the true calibration, then
    the verification the station measured after the solver's first fit (``verified``; else the station is
    still to verify the run)."""
    rng = np.random.default_rng(3)
    segments: list[tuple[SegmentKind, int, Pose, np.ndarray, str | None]] = []
    for roll in range(-180, 181, 45):
        for tilt in range(-90, 91, 45):
            p = Pose(roll_deg=roll, tilt_deg=tilt)
            R = sensor_to_world(0, roll, tilt, np.eye(3))
            segments.append((SegmentKind.STATIC, 0, p, np.array([_counts(rng, R, np.zeros(3))
                                                                 for _ in range(DWELL)]), None))
    for step, (axis, gimbal) in enumerate((("x", "roll_deg"), ("y", "tilt_deg"), ("z", "pan_deg")), start=1):
        start, end = Pose(**{gimbal: -90.0}), Pose(**{gimbal: 90.0})  # type: ignore[arg-type]
        rate = np.zeros(3)
        rate["xyz".index(axis)] = 180.0 * RATE_HZ / TURN

        def at(angle: float, g: str = gimbal) -> np.ndarray:
            q = {"pan_deg": 0.0, "roll_deg": 0.0, "tilt_deg": 0.0, g: angle}
            return sensor_to_world(q["pan_deg"], q["roll_deg"], q["tilt_deg"], np.eye(3))

        still_before = np.array([_counts(rng, at(-90.0), np.zeros(3)) for _ in range(STILL)])
        turning = np.array([_counts(rng, at(-90.0 + 180.0 * (i + 0.5) / TURN), rate) for i in range(TURN)])
        still_after = np.array([_counts(rng, at(90.0), np.zeros(3)) for _ in range(STILL)])
        segments += [(SegmentKind.STILL_BEFORE, step, start, still_before, axis),
                     (SegmentKind.ROTATION, step, end, turning, axis),
                     (SegmentKind.STILL_AFTER, step, end, still_after, axis)]
    routine = {"steps": [{"kind": "poses"}, *[{"kind": "rotation"}] * 3],
               "verify": {"poses_deg": DEFAULT_VERIFY_POSES_DEG}}
    pub.event(RunStarted(station=STATION, line=LINE, run_id=RUN, started_at="t0", routine_name="r",
                         routine_hash="sha256:0", routine=routine, software_version="0",
                         slots=[SlotInfo(slot=0, unit_serial="W1", rate_hz=RATE_HZ)],
                         segments_expected=len(segments)))
    seq0 = 0
    for i, (kind, step, pose, data, axis) in enumerate(segments):
        n = len(data)
        seq = np.arange(seq0, seq0 + n, dtype=np.int64)
        pub.samples(SampleBlockHeader(station=STATION, run_id=RUN, slot=0, unit_serial="W1", block=i, count=n,
                                      rate_hz=RATE_HZ, t0_s=seq0 / RATE_HZ), seq, np.round(data).astype(np.int64))
        rotating = kind is not SegmentKind.STATIC
        pub.event(Segment(run_id=RUN, index=i, step=step, kind=kind, pose=pose, rotation_axis=axis,  # type: ignore[arg-type]
                          rotation_angle_deg=180.0 if rotating else None,
                          ranges=[SlotRange(slot=0, first_seq=seq0, end_seq=seq0 + n)], t_first_s=seq0 / RATE_HZ,
                          t_end_s=(seq0 + n) / RATE_HZ, expected_s=n / RATE_HZ))
        seq0 += n + 10  # the move to the next segment is not logged
    pub.event(RunCompleted(run_id=RUN, ended_at="t1", segments=len(segments), blocks={0: len(segments)}),
              ends_run=False)
    if verified:
        slot = _slot().model_copy(update={"unit_serial": "W1"})
        pub.event(RunVerified(run_id=RUN, ended_at="t2", slots=[slot]))  # type: ignore[arg-type]


def test_a_restarted_solver_fetches_the_run_with_its_verification_and_files_it(
        client: Callable[[], zenoh.Session], tmp_path: Path, fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    keys = LineKeys(LINE)
    pub = StationLink(client(), LINE, STATION)
    reports: queue.Queue[RunReport] = queue.Queue()
    watcher = client()
    sub = watcher.declare_subscriber(keys.solver_reports,
                                     lambda s: reports.put(RunReport.model_validate_json(s.payload.to_bytes())))
    results = ResultsService(client(), ResultsConfig(line=LINE, out=tmp_path / "out", plots=False))
    solver: SolverService | None = None
    try:
        _run_messages(pub)  # no solver on the line: the run waits in the station's retention
        assert [r.run_id for r in pub.retention.listing()] == [RUN]
        solver = SolverService(client(), SolverConfig(line=LINE, warm_poses=45, batch_window_s=0.0),
                               fitter_for(FitSettings()))
        got: dict[str, RunReport] = {}
        while "filed" not in got and "failed" not in got:
            r = reports.get(timeout=60)
            got[r.status] = r
        assert "failed" not in got, got["failed"].reason
        assert got["fitted"].units[0].parameters is not None
        assert got["filed"].units[0].verdict is Verdict.UNRATED, got["filed"].units[0].failed_checks
        assert solver.status()["runs_fetched"] == 1 and solver.status()["verifications_early"] == 1
        [path] = (tmp_path / "out").glob("W1/*/calibration.json")
        record = load_record(path.read_text())
        assert record.verification is not None and len(record.verification.poses) == 4
        verify = [c for c in record.checks if c.name.startswith("verify_")]
        assert len(verify) == 6 and all(c.passed for c in verify)
        assert not [c for c in record.checks if c.failed]
        assert pub.wait_run_report(RUN, 30) is not None and pub.retention.listing() == []  # released: filed
        # the fit itself, against the truth the data were made from
        assert np.allclose(np.diag(record.accel.model_dump()["gain"]), np.diag(TRUE_K["accel"]), rtol=2e-3)
    finally:
        sub.undeclare()
        if solver is not None:
            solver.close()
        results.close()
        pub.close()
