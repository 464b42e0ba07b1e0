"""The verification checks: a unit read back at the verification poses passes with its true calibration,
and each way the calibration (or its reading) can be wrong fails the check that is there to catch it."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from services.calibration.verification import (
    CHECK_NAMES,
    VERIFICATION_FILE,
        verification_csv,
    verify_unit,
)
from shared.kinematics import mounting_matrix, pose_angle_deg, rot_x, rot_y, sensor_to_world
from shared.limits import CheckLimits
from shared.product import OutputLsb
from shared.records import CalibrationRecord, FitQuality, LimitCheck, SensorCalibration, Verdict
from shared.sensor_model import FloatArray, GainModel, SensorKind
from shared.wire.messages import Pose, SlotVerification, VerifyMean, VerifyPose
from stations.routine import DEFAULT_VERIFY_POSES_DEG, pose_rotation_deg

G = 9.81
FIELD = np.array([np.cos(np.radians(70.0)), 0.0, -np.sin(np.radians(70.0))])  # unit Earth field, 70 deg dip
RATE_HZ = 256.0
MOVE_SAMPLES = 700
LIMITS = CheckLimits()
LSB = OutputLsb(accel=1e-3, mag=1e-4, gyro=0.01)
TRUE_K = {"accel": np.diag([6.0e-4, 6.1e-4, 5.9e-4]), "mag": np.diag([1.9e-3, 1.85e-3, 1.88e-3]),
          "gyro": np.diag([0.0152, 0.0155, 0.0150])}
TRUE_B = {"accel": np.array([0.2, -0.15, 0.3]), "mag": np.array([0.3, -0.25, 0.1]),
          "gyro": np.array([0.8, -0.6, 0.4])}
UNITS = {"accel": "m/s^2", "mag": "1", "gyro": "deg/s"}


def _cal(name: str, K: FloatArray, b: FloatArray) -> SensorCalibration:
    q = FitQuality(n_samples=45, rms=0.01, max_abs_residual=0.03, gain_std=[1e-7] * 3, bias_std=[1e-3] * 3,
                   solver_status="Solve_Succeeded", iterations=2, residual_unit=UNITS[name])
    return SensorCalibration(sensor=SensorKind(name), model=GainModel.DIAGONAL, gain=np.diag(K).tolist(),
                             bias=b.tolist(), bias_raw=np.linalg.solve(K, b).tolist(), output_unit=UNITS[name],
                             quality=q, verdict=Verdict.PASS)


def _record(scale: dict[str, FloatArray] | None = None, gyro_bias: FloatArray | None = None) -> CalibrationRecord:
    """The unit's record: the true calibration, or one whose sensor rows are scaled (``c = s K (u - B)``)."""
    cals = {}
    for name in ("accel", "mag", "gyro"):
        s = np.diag((scale or {}).get(name, np.ones(3)))
        K, b = s @ TRUE_K[name], s @ TRUE_B[name]
        if name == "gyro" and gyro_bias is not None:
            b = gyro_bias
        cals[name] = _cal(name, K, b)
    return CalibrationRecord(
        unit_serial="U1", station="g1", line="l", run_id="r1", slot=0, started_at="t0", ended_at="t1",
        routine_name="r", routine_hash="sha256:0", software_version="1", solver_version="1", verdict=Verdict.UNRATED,
        **cals)


def _rotvec_deg(R: FloatArray) -> FloatArray:
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return np.asarray(np.degrees(angle) * axis, dtype=float)


@dataclass
class Truth:
    """How the unit really sits and what the world is like at each pose."""

    mounting: FloatArray = field(default_factory=lambda: np.eye(3))
    #: A disturbed Earth field at one pose (index -> world field).
    field_at: dict[int, FloatArray] = field(default_factory=dict)

    def calibrated(self, poses: list[Pose]) -> list[tuple[FloatArray, FloatArray, FloatArray, FloatArray | None]]:
        """Per pose: true accel, mag, gyro at rest, and the gyro's integral over the move there (deg)."""
        out = []
        prev: FloatArray | None = None
        for i, p in enumerate(poses):
            R = sensor_to_world(p.pan_deg, p.roll_deg, p.tilt_deg, self.mounting)
            turned = None if prev is None else _rotvec_deg(prev.T @ R)
            out.append((R.T @ np.array([0.0, 0.0, G]), R.T @ self.field_at.get(i, FIELD), np.zeros(3), turned))
            prev = R
        return out


def _slot(output: str = "raw", truth: Truth | None = None, lsb: OutputLsb = LSB) -> SlotVerification:
    """What the station sends: raw counts through the true calibration, or the unit's own output counts."""
    poses = [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in DEFAULT_VERIFY_POSES_DEG]
    scale = {"accel": lsb.accel, "mag": lsb.mag, "gyro": lsb.gyro}

    def counts(name: str, c: FloatArray) -> list[float]:
        if output == "unit":
            return (c / scale[name]).tolist()
        return np.linalg.solve(TRUE_K[name], c + TRUE_B[name]).tolist()

    out = []
    for p, (a, m, g, turned) in zip(poses, (truth or Truth()).calibrated(poses), strict=True):
        dwell = VerifyMean(count=256, mean=counts("accel", a) + counts("gyro", g) + counts("mag", m), sd=[0.0] * 9)
        move = None
        if turned is not None:
            rate = turned * RATE_HZ / MOVE_SAMPLES
            move = VerifyMean(count=MOVE_SAMPLES, mean=counts("accel", a) + counts("gyro", rate) + counts("mag", m),
                              sd=[0.0] * 9)
        out.append(VerifyPose(pose=p, dwell=dwell, move=move, t_first_s=0.0, t_end_s=1.0))
    return SlotVerification(slot=0, unit_serial="U1", output=output,  # type: ignore[arg-type]
                            writer="tests:write" if output == "unit" else "", poses=out)


def _checks(slot: SlotVerification, record: CalibrationRecord | None = None, limits: CheckLimits = LIMITS,
            lsb: OutputLsb | None = LSB, mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
            ) -> dict[str, LimitCheck]:
    _, checks = verify_unit(slot, record or _record(), lsb, RATE_HZ, mounting_deg, G, 1.0, limits)
    return {c.name: c for c in checks}


def _failed(checks: dict[str, LimitCheck]) -> set[str]:
    return {n for n, c in checks.items() if c.failed}


@pytest.mark.parametrize("output", ["raw", "unit"])
def test_the_true_calibration_passes_every_check(output: str) -> None:
    slot = _slot(output)
    verification, checks = verify_unit(slot, _record(), LSB, RATE_HZ, (0.0, 0.0, 0.0), G, 1.0, LIMITS)
    assert [c.name for c in checks] == list(CHECK_NAMES)
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    assert all(c.value is not None and c.value < 1e-6 for c in checks)
    assert verification.output == output and len(verification.poses) == 4
    p = verification.poses[1]
    assert p.pose_deg == (0.0, 110.0, 30.0)
    assert np.linalg.norm(p.accel_mps2) == pytest.approx(G)
    assert p.dip_deg == pytest.approx(90.0 + 70.0, abs=1e-6)  # up against a field 70 deg below horizontal
    assert p.move_angle_deg == pytest.approx(90.0) and p.move_gyro_deg == pytest.approx(90.0)
    assert verification.poses[0].move_angle_deg is None
    csv = verification_csv(verification).splitlines()
    assert VERIFICATION_FILE == "verification.csv" and len(csv) == 5
    assert csv[0].startswith("pan_deg,roll_deg,tilt_deg,ax,ay,az,gx,gy,gz,mx,my,mz")
    assert csv[1].endswith(",,")  # the first pose has no move


def test_the_move_angles_of_the_shipped_verification_are_its_one_axis_turns() -> None:
    poses = [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in DEFAULT_VERIFY_POSES_DEG]
    assert [round(pose_rotation_deg(a, b), 6) for a, b in itertools.pairwise(poses)] == [90.0, 80.0, 90.0]
    # a mounting multiplies both poses from the right: the angle between them does not change
    assert pose_angle_deg((0, 20, 30), (0, 110, 30)) == pytest.approx(90.0)
    assert pose_angle_deg((10, 0, 0), (10, 0, 0)) == pytest.approx(0.0, abs=1e-6)


def _worst_magnitude_error(sensor: str, s: FloatArray) -> float:
    """Independently: the largest relative magnitude error of a row-scaled calibration over the poses."""
    poses = [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in DEFAULT_VERIFY_POSES_DEG]
    truths = Truth().calibrated(poses)
    i, m = (0, G) if sensor == "accel" else (1, 1.0)
    return max(abs(float(np.linalg.norm(s * t[i])) / m - 1) for t in truths)


@pytest.mark.parametrize("gain", [2.0, 1.05])
def test_an_accelerometer_gain_off_on_one_axis_fails_the_accel_magnitude(gain: float) -> None:
    s = np.array([gain, 1.0, 1.0])
    checks = _checks(_slot(), _record({"accel": s}))
    assert _failed(checks) >= {"verify_accel_magnitude"} and "verify_mag_magnitude" not in _failed(checks)
    assert checks["verify_accel_magnitude"].value == pytest.approx(_worst_magnitude_error("accel", s))
    assert "worst at pose" in checks["verify_accel_magnitude"].detail


def test_a_magnetometer_gain_off_fails_the_mag_magnitude() -> None:
    s = np.array([1.0, 1.05, 1.0])
    checks = _checks(_slot(), _record({"mag": s}))
    assert "verify_mag_magnitude" in _failed(checks) and "verify_accel_magnitude" not in _failed(checks)
    assert checks["verify_mag_magnitude"].value == pytest.approx(_worst_magnitude_error("mag", s))


def test_a_gyro_gain_twice_too_big_fails_the_rotation_angle_only() -> None:
    s = np.array([2.0, 1.0, 1.0])  # the roll move turns mostly about the sensor's x axis
    checks = _checks(_slot(), _record({"gyro": s}))
    assert _failed(checks) == {"verify_rotation_angle"}
    poses = [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in DEFAULT_VERIFY_POSES_DEG]
    turns = [t[3] for t in Truth().calibrated(poses)[1:]]
    expected = max(abs(float(np.linalg.norm(s * t) - np.linalg.norm(t))) for t in turns if t is not None)
    # against the fields' turn about the gyro's own (skewed) axis: within a few deg of the kinematics' figure
    assert checks["verify_rotation_angle"].value == pytest.approx(expected, abs=2.0) and expected > 50
    assert "the move to pose 1" in checks["verify_rotation_angle"].detail
    half = _checks(_slot(), _record({"gyro": np.array([1.0, 1.0, 1.002])}))  # 0.2 %: within 1 deg
    assert not _failed(half)


def test_a_gyro_bias_with_its_sign_flipped_fails_the_gyro_at_rest() -> None:
    checks = _checks(_slot(), _record(gyro_bias=-TRUE_B["gyro"]))
    assert "verify_gyro_rest" in _failed(checks)
    assert checks["verify_gyro_rest"].value == pytest.approx(1.6)  # twice the largest bias component, deg/s
    left = _checks(_slot(), _record(gyro_bias=np.zeros(3)))  # 0.8 deg/s left: within the limit of 1
    assert "verify_gyro_rest" not in _failed(left) and left["verify_gyro_rest"].value == pytest.approx(0.8)
    tight = _checks(_slot(), _record(gyro_bias=np.zeros(3)), CheckLimits(verify_gyro_rest_max_dps=0.5))
    assert "verify_gyro_rest" in _failed(tight)


def test_a_unit_seated_rotated_fails_the_gravity_direction() -> None:
    turned = Truth(mounting=mounting_matrix(0.0, 0.0, 90.0))
    checks = _checks(_slot(truth=turned))
    assert _failed(checks) == {"verify_gravity_angle"}  # magnitudes, dip and gyro agree: only the direction
    assert checks["verify_gravity_angle"].value > 20
    assert not _failed(_checks(_slot(truth=turned), mounting_deg=(0.0, 0.0, 90.0)))  # configured as it sits
    slight = Truth(mounting=rot_x(1.25))  # half the limit off: passes
    assert not _failed(_checks(_slot(truth=slight)))


def test_a_field_disturbed_at_one_pose_fails_the_dip_spread() -> None:
    disturbed = Truth(field_at={2: rot_y(4.0) @ FIELD})  # 4 deg steeper there
    checks = _checks(_slot(truth=disturbed))
    assert "verify_dip_spread" in _failed(checks)
    assert checks["verify_dip_spread"].value == pytest.approx(4.0, abs=0.5)
    assert "verify_mag_magnitude" not in _failed(checks)
    assert not _failed(_checks(_slot(truth=Truth(field_at={2: rot_y(1.0) @ FIELD}))))


def test_raw_and_unit_output_mixed_up_fail() -> None:
    unit_counts_as_raw = _slot("unit").model_copy(update={"output": "raw"})
    assert {"verify_accel_magnitude", "verify_mag_magnitude"} <= _failed(_checks(unit_counts_as_raw))
    raw_as_unit = _slot("raw").model_copy(update={"output": "unit"})
    assert {"verify_accel_magnitude", "verify_mag_magnitude"} <= _failed(_checks(raw_as_unit))


def test_the_writers_lsb_twice_too_big_fails() -> None:
    doubled = OutputLsb(accel=2 * LSB.accel, mag=2 * LSB.mag, gyro=2 * LSB.gyro)
    checks = _checks(_slot("unit"), lsb=doubled)
    assert {"verify_accel_magnitude", "verify_mag_magnitude", "verify_rotation_angle"} <= _failed(checks)
    assert checks["verify_accel_magnitude"].value == pytest.approx(1.0)
    failed = _checks(_slot("unit"), lsb=None)
    assert _failed(failed) == {"verification"} and "output_lsb" in failed["verification"].detail


def test_a_slot_not_verified_fails_unless_its_fit_failed_already() -> None:
    cut = SlotVerification(slot=0, unit_serial="U1", output="unit", reason="the write failed: port busy")
    verification, checks = verify_unit(cut, _record(), LSB, RATE_HZ, (0, 0, 0), G, 1.0, LIMITS)
    assert [(c.name, c.passed, c.value) for c in checks] == [("verification", False, None)]
    assert "the write failed: port busy" in checks[0].detail and verification.reason == cut.reason
    skipped = cut.model_copy(update={"skipped": True, "reason": "no parameters: the fit failed"})
    assert verify_unit(skipped, _record(), LSB, RATE_HZ, (0, 0, 0), G, 1.0, LIMITS)[1] == []
    short = _slot().model_copy(update={"reason": "aborted after pose 2"})
    short = short.model_copy(update={"poses": short.poses[:2]})
    checks_short = _checks(short)
    assert _failed(checks_short) == {"verification"} and len(checks_short) == 7


def test_a_pose_or_move_without_samples_cannot_be_measured_and_fails() -> None:
    slot = _slot()
    empty = slot.poses[2].model_copy(update={"dwell": VerifyMean(count=0, mean=[0.0] * 9, sd=[0.0] * 9),
                                             "move": None})
    checks = _checks(slot.model_copy(update={"poses": [*slot.poses[:2], empty, slot.poses[3]]}))
    assert set(CHECK_NAMES) == _failed(checks)
    assert all(checks[n].value is None for n in CHECK_NAMES)
    assert "pose 2 (pan 0, roll 110, tilt -50 deg) has no samples" in checks["verify_accel_magnitude"].detail
    assert "the move to pose 2" in checks["verify_rotation_angle"].detail


def test_a_move_with_non_finite_gyro_means_fails_the_rotation_check_wherever_it_is() -> None:
    slot = _slot()
    for i in (1, 3):  # not only the first move: a NaN must not slip past the worst of the others
        poses = list(slot.poses)
        move = poses[i].move
        assert move is not None
        poses[i] = poses[i].model_copy(update={"move": move.model_copy(update={"mean": [math.nan] * 9})})
        checks = _checks(slot.model_copy(update={"poses": poses}))
        assert "verify_rotation_angle" in _failed(checks)
        assert "non-finite gyro means" in checks["verify_rotation_angle"].detail
