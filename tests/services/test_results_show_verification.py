"""A record with a verification phase: ``results show`` prints its poses and errors, and the unit's
report lists its verify checks with the others."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from services.calibration.verification import verify_unit
from services.results.page import unit_page
from services.results.store import ResultStore
from shared.limits import CheckLimits
from shared.records import CalibrationRecord, Verdict
from tests.services.calibration.test_verification import LSB, RATE_HZ, _record, _slot


def _verified(scale_accel_x: float = 1.0) -> CalibrationRecord:
    rec = _record({"accel": np.array([scale_accel_x, 1.0, 1.0])})
    verification, checks = verify_unit(_slot(), rec, LSB, RATE_HZ, (0.0, 0.0, 0.0), 9.81, 1.0, CheckLimits())
    verdict = CalibrationRecord.overall([rec.accel, rec.mag, rec.gyro], checks, rated=False)
    return rec.model_copy(update={"verification": verification, "checks": checks, "verdict": verdict})


def _show(tmp_path: Path, record: CalibrationRecord, capsys: pytest.CaptureFixture[str]) -> str:
    store = ResultStore(tmp_path)
    store.store(record, {})
    store.close()
    assert main(["results", "show", record.unit_serial, "--out", str(tmp_path)]) == 0
    return capsys.readouterr().out


def test_show_prints_the_verification_poses_and_their_errors(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    record = _verified(1.05)
    assert record.verification is not None
    out = _show(tmp_path, record, capsys)
    assert "U1: FAIL" in out and "failed checks: unit.verify_accel_magnitude" in out
    assert "verification: applied on the line to raw counts, 4 pose(s)" in out
    assert "failed unit.verify_accel_magnitude:" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("      0, 110, -50")]
    assert len(rows) == 1  # pan, roll, tilt, then the errors: |a| in %, |m| in %, gravity, dip
    pose = record.verification.poses[2]
    assert [float(x) for x in rows[0][3:7]] == pytest.approx(
        [100 * pose.accel_magnitude_error_rel, 100 * pose.mag_magnitude_error_rel, pose.gravity_angle_deg,
         pose.dip_deg], abs=0.01)
    assert abs(pose.accel_magnitude_error_rel) > 0.003 and pose.dip_deg > 100
    assert rows[0][-2:] == ["80.00", "80.00"]  # the tilt move: kinematics and the gyro's integral


def test_show_says_why_a_unit_was_not_verified(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record()
    reason = "no verification from station g1 within 600 s; the unit was not verified: test it again"
    verification, checks = verify_unit(_slot().model_copy(update={"poses": [], "reason": reason}), rec, LSB,
                                       RATE_HZ, (0.0, 0.0, 0.0), 9.81, 1.0, CheckLimits())
    out = _show(tmp_path, rec.model_copy(update={"verification": verification, "checks": checks,
                                                 "verdict": Verdict.FAIL}), capsys)
    assert f"failed unit.verification: n/a outside .. ({reason})" in out
    assert f"verification: applied on the line to raw counts, 0 pose(s); {reason}" in out


def test_the_unit_report_lists_the_verify_checks() -> None:
    html = unit_page(_verified(), {})
    for name in ("verify_accel_magnitude", "verify_mag_magnitude", "verify_gravity_angle", "verify_dip_spread",
                 "verify_gyro_rest", "verify_rotation_angle"):
        assert f"unit.{name}" in html
    # and the poses themselves, as the unit read them back
    rec = _verified()
    assert rec.verification is not None and rec.verification.poses
    assert "read back at poses the fit did not use" in html and "applied on the line to raw counts" in html
    first = rec.verification.poses[0]
    assert f"<td class=num>{first.accel_magnitude_error_rel * 100:+.3f}</td>" in html
    assert html.count("<td class=num>") >= 7 * len(rec.verification.poses)


def test_show_gives_the_runs_length_on_the_stations_clock_and_the_wait_for_the_fit(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    record = _verified()
    assert record.verification is not None
    record = record.model_copy(update={"cycle_s": 22.63, "verification": record.verification.model_copy(
        update={"fit_wait_s": 1.38})})
    out = _show(tmp_path, record, capsys)
    assert "run: 22.6 s on the station's clock; it waited 1.4 s (real) for the fit before verifying" in out
