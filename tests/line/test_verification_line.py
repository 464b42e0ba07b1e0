"""The calibration reaches the unit, through the whole line: the solver's fit is written into each simulated
unit's register over its port, the unit then reports calibrated values, and the station reads them at poses
the fit did not use; the solver files each record with that verification's checks.

The in-process line with the default routine (the report's script and its verification) and the simulated
product, whose writer is the simulated unit's register. A unit whose register stores a corrupted value (a
flash write error the unit does not notice) passes its fit and fails the verification.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from shared.records import CalibrationRecord, Verdict
from shared.wire.messages import Pose
from stations.routine import default_routine, pose_rotation_deg
from stations.sim.faults import fault_named
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import acked, records, reports

VERIFY_CHECKS = {"verify_accel_magnitude", "verify_mag_magnitude", "verify_gravity_angle", "verify_dip_spread",
                 "verify_gyro_rest", "verify_rotation_angle"}


def _fit_poses() -> list[Pose]:
    routine = default_routine()
    poses: list[Pose] = []
    for step in routine.steps:
        poses += step.poses() if hasattr(step, "poses") else [step.start_pose(), step.end_pose()]  # type: ignore[union-attr]
    return poses


def _checks(record: CalibrationRecord) -> dict[str, Any]:
    return {c.name: c for c in record.checks}


def test_written_units_are_verified_at_poses_the_fit_did_not_use(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False)
    line.add_station("ver", slots=2, time_scale=TIME_SCALE, seed=31)  # slot 0 line output, slot 1 framed
    outcome = line.run_all()["ver"]
    assert outcome.completed, outcome.reason
    first = reports(line, 1, timeout_s=120)["ver"]
    assert first.status == "fitted"
    # the station was given every unit's full K and b to write
    for unit in first.units:
        assert unit.parameters is not None
        assert np.shape(unit.parameters.accel.gain) == (3, 3)
    acked(line, 2, timeout_s=120)
    recs = records(line.out)
    assert len(recs) == 2
    fit_poses = _fit_poses()
    for rec in recs:
        assert rec.verdict is Verdict.PASS, rec.failed_checks()
        v = rec.verification
        assert v is not None and v.output == "unit" and "unit_writer" in v.writer and not v.reason
        assert len(v.poses) == 4
        checks = _checks(rec)
        assert set(checks) >= VERIFY_CHECKS, sorted(checks)
        assert all(checks[name].passed for name in VERIFY_CHECKS)
        for p in v.poses:  # none of them is a pose the fit used
            pose = Pose(pan_deg=p.pose_deg[0], roll_deg=p.pose_deg[1], tilt_deg=p.pose_deg[2])
            assert min(pose_rotation_deg(pose, q) for q in fit_poses) >= 5.0
            assert abs(p.accel_magnitude_error_rel) < 0.005 and abs(p.mag_magnitude_error_rel) < 0.01
        moved = [p for p in v.poses if p.move_angle_deg is not None]
        assert len(moved) == 3
        for p in moved:  # the gyro's integral over each move gives the angle the gimbal turned
            assert p.move_gyro_deg is not None and abs(p.move_gyro_deg - p.move_angle_deg) < 1.0  # type: ignore[operator]


def test_a_corrupted_register_write_fails_the_verification_of_that_unit_only(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False)
    line.add_station("bad", slots=2, time_scale=TIME_SCALE, seed=32, faults=[fault_named("cal-write-corrupt", 0)])
    assert line.run_all()["bad"].completed
    acked(line, 2, timeout_s=120)
    by_slot = {r.slot: r for r in records(line.out)}
    bad, good = by_slot[0], by_slot[1]
    assert good.verdict is Verdict.PASS, good.failed_checks()
    assert bad.verdict is Verdict.FAIL
    # the fit itself was good: only the verification of what the unit stored fails
    assert all(c.passed is not False for c in bad.checks if not c.name.startswith("verify"))
    assert "unit.verify_accel_magnitude" in bad.failed_checks()
    final = line.monitor.reports
    seen = [final.get(timeout=60) for _ in range(2)]
    units = {u.unit_serial: u for r in seen for u in r.units if r.final}
    assert units[bad.unit_serial].verdict is Verdict.FAIL
    assert "unit.verify_accel_magnitude" in units[bad.unit_serial].failed_checks
