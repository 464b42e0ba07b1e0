"""The verification phase: a unit's written calibration read back at poses the fit did not use.

After the fit the station writes each unit's parameters (or, without a writer, the line applies them to
raw counts by eq. 1, ``c = K u - b``; the mean of an affine map is the map of the mean) and measures at
the routine's ``[verify]`` poses. This is the report's Figures 5 and 6 made into a gate: once calibrated,
the accelerometer and magnetometer read the fields' magnitudes in every orientation (Figure 5), gravity
points where the pose says (Figure 6), the angle between gravity and the Earth field is the same wherever
the unit points, the gyroscope reads zero at rest and its integral over each move is the angle the gimbal
turned (each move turns one gimbal axis, so it is a rotation about one fixed axis).

Every figure is a ``LimitCheck`` made by ``Window.check``: one that cannot be measured fails.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from services.calibration.crosscheck import angle_between_deg, predicted_gravity
from shared.calibration import gain_and_bias
from shared.errors import DataError
from shared.kinematics import mounting_matrix, pose_angle_deg
from shared.limits import CheckLimits, Window
from shared.product import OutputLsb
from shared.records import CalibrationRecord, LimitCheck, SensorCalibration, Verification, VerificationPose
from shared.sensor_model import FloatArray
from shared.wire.messages import Pose, SlotVerification

#: Channels of a ``VerifyMean``: ax ay az gx gy gz mx my mz.
_ACCEL, _GYRO, _MAG = slice(0, 3), slice(3, 6), slice(6, 9)
CHECK_NAMES = ("verify_accel_magnitude", "verify_mag_magnitude", "verify_gravity_angle", "verify_dip_spread",
               "verify_gyro_rest", "verify_rotation_angle")


def _angles(pose: Pose) -> tuple[float, float, float]:
    return pose.pan_deg, pose.roll_deg, pose.tilt_deg


def _angle_deg(a: FloatArray, b: FloatArray) -> float:
    return float(angle_between_deg(a, b))


#: Smallest share of a field perpendicular to a move's axis for it to measure the move (as for eq. 7's turns).
_MIN_SHARE = {"accel": 0.5, "mag": 0.2}


def _field_turn(ends: list[tuple[FloatArray, FloatArray]], n: FloatArray) -> tuple[float, str, float] | None:
    """The angle a move turned, as the calibrated fields saw it between the dwells before and after: each
    field projected on the plane perpendicular to the move's axis ``n`` (the gyro's own: the servos' pots
    make the commanded turn differ from the real one). Gravity where it turns enough, else the Earth field;
    None when neither does."""
    for k, name in ((0, "accel"), (1, "mag")):
        u, v = ends[0][k], ends[1][k]
        pu, pv = u - (u @ n) * n, v - (v @ n) * n
        share = min(float(np.linalg.norm(pu) / np.linalg.norm(u)), float(np.linalg.norm(pv) / np.linalg.norm(v)))
        if np.isfinite(share) and share >= _MIN_SHARE[name]:
            return _angle_deg(pu, pv), name, share
    return None


def _where(i: int, pose: Pose) -> str:
    return f"pose {i} (pan {pose.pan_deg:g}, roll {pose.roll_deg:g}, tilt {pose.tilt_deg:g} deg)"


class _Apply:
    """Turns a slot's means into calibrated values: ``unit`` counts times the writer's lsb, or eq. 1 on raw."""

    def __init__(self, output: str, record: CalibrationRecord, lsb: OutputLsb | None) -> None:
        self.scale: dict[str, float] = {}
        self.cal: dict[str, tuple[FloatArray, FloatArray]] = {}
        if output == "unit":
            if lsb is None:
                raise DataError("the station read the unit's own calibrated output, but the product names no "
                                "writer output_lsb to scale its counts; give the product a [writer] with "
                                "output_lsb, or verify on the line (no writer)")
            self.scale = {"accel": lsb.accel, "mag": lsb.mag, "gyro": lsb.gyro}
            return
        for name in ("accel", "mag", "gyro"):
            cal = getattr(record, name)
            if not isinstance(cal, SensorCalibration):
                raise DataError(f"the station sent raw counts, but the record has no {name} calibration to apply "
                                "(its fit was refused); the unit cannot be verified")
            self.cal[name] = gain_and_bias(cal)

    def __call__(self, name: str, mean: Sequence[float]) -> FloatArray:
        u = np.asarray(mean, dtype=float)
        if self.scale:
            scaled: FloatArray = u * self.scale[name]
            return scaled
        K, b = self.cal[name]
        calibrated: FloatArray = K @ u - b
        return calibrated


def _failed(name: str, detail: str, unit: str = "") -> LimitCheck:
    return Window().check(name, None, unit, detail)


def verify_unit(slot: SlotVerification, record: CalibrationRecord, lsb: OutputLsb | None, rate_hz: float,
                mounting_deg: Sequence[float], gravity_mps2: float, mag_field: float,
                limits: CheckLimits) -> tuple[Verification, list[LimitCheck]]:
    """The unit's verification and its checks (``verify_*``, and ``verification`` when it was not, or not
    completely, verified): eq. 1 applied to the means (or the unit's own output), then the report's
    Figures 5-6 as limits (calibrated field magnitudes, gravity direction after calibration).
    ``gravity_mps2`` and ``mag_field`` are the fit's eq. 6 ``m`` of each field;
    ``rate_hz`` the slot's sample rate (the gyro's integral over a move is ``mean * count / rate_hz``);
    ``mounting_deg`` the units' configured mounting, for the predicted gravity direction."""
    base = Verification(output=slot.output, writer=slot.writer, reason=slot.reason)
    if slot.skipped:  # no parameters were given: the unit failed its fit already
        return base, []
    if not slot.poses:
        return base, [_failed("verification", slot.reason or "the station measured no verification pose for the "
                              "unit; it was not verified: test it again")]
    checks: list[LimitCheck] = []
    if slot.reason:  # cut short: what was measured is checked, but it is not a whole verification
        checks.append(_failed("verification", f"not completely verified: {slot.reason}"))
    try:
        calibrated = _Apply(slot.output, record, lsb)
    except DataError as exc:
        return base.model_copy(update={"reason": str(exc)}), [*checks, _failed("verification", str(exc))]

    mounting = mounting_matrix(*mounting_deg)
    poses: list[VerificationPose] = []
    accel_err: list[tuple[float, str]] = []  # (|error|, where) per measured pose
    mag_err: list[tuple[float, str]] = []
    grav: list[tuple[float, str]] = []
    gyro_rest: list[tuple[float, str]] = []
    dips: list[tuple[float, str]] = []
    moves: list[tuple[float, float, str]] = []  # (|error|, field share, where)
    unmeasured: list[str] = []
    missing_moves: list[str] = []
    for i, vp in enumerate(slot.poses):
        where = _where(i, vp.pose)
        move_angle = move_gyro = None
        if i > 0:
            move_angle = pose_angle_deg(_angles(slot.poses[i - 1].pose), _angles(vp.pose))
            if vp.move is None or vp.move.count == 0:
                missing_moves.append(f"the move to {where} has no samples")
            else:
                integral = calibrated("gyro", vp.move.mean[_GYRO]) * vp.move.count / rate_hz
                turned = float(np.linalg.norm(integral))
                ends = [(calibrated("accel", p.dwell.mean[_ACCEL]), calibrated("mag", p.dwell.mean[_MAG]))
                        for p in (slot.poses[i - 1], vp)] if slot.poses[i - 1].dwell.count and vp.dwell.count \
                    else None
                if math.isfinite(turned):
                    move_gyro = turned
                    seen = _field_turn(ends, integral / turned) if ends is not None and turned > 0 else None
                    # A field only partly perpendicular to the axis turns on a smaller circle, where its own
                    # errors (a disturbance at one pose) move the angle 1/share as much: so does the limit.
                    if seen is None:  # no field turned enough about this axis: the gimbal's kinematics
                        reference, share = move_angle, 1.0
                        said = f"the gimbal turned {move_angle:.2f} deg (no field turned)"
                    else:
                        reference, share = seen[0], seen[2]
                        said = (f"the {seen[1]} turned {seen[0]:.2f} deg ({seen[2]:.2f} of it perpendicular; the "
                                f"gimbal commanded {move_angle:.2f})")
                    moves.append((abs(turned - reference), share, f"the move to {where}: the gyro integrates "
                                  f"{turned:.2f} deg, {said}"))
                else:  # max() would pass over a NaN that is not first: no evidence is a failure
                    missing_moves.append(f"the move to {where} has non-finite gyro means")
        if vp.dwell.count == 0:
            unmeasured.append(f"{where} has no samples")
            continue
        a, g, m = (calibrated(name, vp.dwell.mean[ch]) for name, ch in
                   (("accel", _ACCEL), ("gyro", _GYRO), ("mag", _MAG)))
        if not all(np.all(np.isfinite(x)) for x in (a, g, m)):
            unmeasured.append(f"{where} has non-finite means")
            continue
        up = predicted_gravity(np.array([_angles(vp.pose)]), mounting)[0]
        a_rel = float(np.linalg.norm(a)) / gravity_mps2 - 1.0
        m_rel = float(np.linalg.norm(m)) / mag_field - 1.0
        g_ang = _angle_deg(a, up)
        dip = _angle_deg(a, m)
        accel_err.append((abs(a_rel), f"{where}: |a| {np.linalg.norm(a):.4f} m/s^2 against {gravity_mps2:g}"))
        mag_err.append((abs(m_rel), f"{where}: |m| {np.linalg.norm(m):.4f} against {mag_field:g}"))
        grav.append((g_ang, f"{where}: gravity {g_ang:.2f} deg from the pose's prediction"))
        gyro_rest.append((float(np.max(np.abs(g))), f"{where}: {np.round(g, 3).tolist()} deg/s at rest"))
        dips.append((dip, where))
        poses.append(VerificationPose(
            pose_deg=_angles(vp.pose), accel_mps2=a.tolist(), mag=m.tolist(),
            gyro_dps=g.tolist(), accel_magnitude_error_rel=a_rel, mag_magnitude_error_rel=m_rel,
            gravity_angle_deg=g_ang, dip_deg=dip, move_angle_deg=move_angle, move_gyro_deg=move_gyro))

    def worst(name: str, items: list[tuple[float, str]], high: float, unit: str, gaps: list[str]) -> LimitCheck:
        if gaps or not items:
            why = "; ".join(gaps) or "no pose was measured"
            return _failed(name, f"could not be measured: {why}", unit)
        value, where = max(items, key=lambda x: x[0])
        return Window(high=high).check(name, value, unit, f"worst at {where}")

    field_max = limits.verify_field_magnitude_max_rel
    checks += [
        worst("verify_accel_magnitude", accel_err, field_max, "relative", unmeasured),
        worst("verify_mag_magnitude", mag_err, field_max, "relative", unmeasured),
        worst("verify_gravity_angle", grav, limits.verify_gravity_angle_max_deg, "deg", unmeasured),
    ]
    if unmeasured or len(dips) < 2:
        checks.append(_failed("verify_dip_spread", "could not be measured: " + (
            "; ".join(unmeasured) or "fewer than 2 poses measured"), "deg"))
    else:
        lo, hi = min(dips), max(dips)
        checks.append(Window(high=limits.verify_dip_spread_max_deg).check(
            "verify_dip_spread", hi[0] - lo[0], "deg",
            f"dip {lo[0]:.2f} deg at {lo[1]} to {hi[0]:.2f} deg at {hi[1]}"))
    checks.append(worst("verify_gyro_rest", gyro_rest, limits.verify_gyro_rest_max_dps, "deg/s", unmeasured))
    tol = limits.rotation_angle_max_error_deg
    move_gaps = missing_moves if len(slot.poses) > 1 else ["a single pose has no move"]
    if move_gaps or not moves:
        checks.append(worst("verify_rotation_angle", [], tol, "deg", move_gaps))
    else:
        error, share, where = max(moves, key=lambda m: m[0] * m[1])
        checks.append(Window(high=tol / share).check("verify_rotation_angle", error, "deg", f"worst at {where}"))
    return base.model_copy(update={"poses": poses}), checks


#: Columns of ``verification.csv``, one row per verification pose (calibrated means, output units).
CSV_COLUMNS = ("pan_deg", "roll_deg", "tilt_deg", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz",
               "accel_magnitude_error_rel", "mag_magnitude_error_rel", "gravity_angle_deg", "dip_deg",
               "move_angle_deg", "move_gyro_deg")
VERIFICATION_FILE = "verification.csv"


def verification_csv(verification: Verification) -> str:
    """The verification's poses as a dataset file (a move's figures are empty at the first pose)."""
    rows = [",".join(CSV_COLUMNS)]
    for p in verification.poses:
        values: list[float | None] = [*p.pose_deg, *p.accel_mps2, *p.gyro_dps, *p.mag, p.accel_magnitude_error_rel,
                                      p.mag_magnitude_error_rel, p.gravity_angle_deg, p.dip_deg, p.move_angle_deg,
                                      p.move_gyro_deg]
        rows.append(",".join("" if v is None else repr(float(v)) for v in values))
    return "\n".join(rows) + "\n"

