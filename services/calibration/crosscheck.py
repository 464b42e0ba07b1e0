"""Independent evidence for a calibration: what other sensors, the gimbal's kinematics and the clock say.

A fit's residual proves little when the fit is (nearly) exactly determined: eq. 7 has one equation per
unknown gain, so its residual is zero whatever the data. These functions measure the same quantities
another way:

- ``rotation_angle``: the angle a gyro rotation really turned, from the accelerometer (gravity) or the
  magnetometer (the Earth field) before, during and after it, against the commanded ``r`` of eq. 7;
- ``pose_consistency``: the calibrated gravity direction at every static pose against the direction the
  commanded gimbal angles predict (``shared/kinematics.py``), and the rotation that best maps one onto
  the other (a unit seated rotated in its slot);
- ``sample_period``: the device's sample period from its sequence numbers against the station's clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.kinematics import sensor_to_world
from shared.sensor_model import FloatArray

#: The two sensor axes spanning the plane perpendicular to each rotation axis, right-handed.
_PLANE = {0: (1, 2), 1: (2, 0), 2: (0, 1)}
#: Smallest share of a field perpendicular to the rotation axis for its direction to measure the angle.
MIN_PERPENDICULAR = 0.2
#: Smallest share at which the accelerometer is preferred (gravity is far stronger than its noise).
ACCEL_PERPENDICULAR = 0.5


@dataclass(frozen=True)
class RotationAngle:
    angle_deg: float
    #: ``accel`` or ``mag``: whose direction measured it.
    sensor: str
    #: Share of that field perpendicular to the rotation axis (1: ideal, small: poorly conditioned).
    perpendicular: float
    #: ``calibrated`` (the unit's own accel/mag calibration) or ``ellipse`` (the file alone: the field's
    #: trace in the plane, centred and scaled by an ellipse fit).
    method: str
    #: Standard deviation of the measurement where it is known: the ellipse fit's, by bootstrap (a partial
    #: arc leaves its centre poorly determined: ~0.2 deg for gravity, ~1 deg for the Earth field's
    #: horizontal component); 0 with a calibration, whose vectors are far more precise than the limits.
    sd_deg: float = 0.0


Calibration = tuple[FloatArray, FloatArray]  # (K 3x3, b 3)


Ellipse = tuple[FloatArray, FloatArray]  # centre (2,) and semi-axes (2,), raw counts


def _ellipse_fit(xy: FloatArray) -> Ellipse | None:
    """The axis-aligned ellipse ``A x^2 + B y^2 + C x + D y = 1`` (centred, scaled coordinates) through the
    trace of a field turning in a plane, by linear least squares; None if it is no ellipse."""
    mu = xy.mean(axis=0)
    scale = float(np.max(np.abs(xy - mu))) or 1.0
    v = (xy - mu) / scale
    design = np.column_stack([v[:, 0] ** 2, v[:, 1] ** 2, v[:, 0], v[:, 1]])
    coef, *_ = np.linalg.lstsq(design, np.ones(len(v)), rcond=None)
    A, B, C, D = coef
    if A <= 0 or B <= 0:
        return None
    G = 1 + C * C / (4 * A) + D * D / (4 * B)
    if G <= 0:
        return None
    centre = mu + scale * np.array([-C / (2 * A), -D / (2 * B)])
    return centre, scale * np.sqrt(np.array([G / A, G / B]))


def _on_circle(xy: FloatArray, ellipse: Ellipse) -> FloatArray:
    centre, axes = ellipse
    return (xy - centre) / axes


def _turned(inplane: FloatArray) -> float:
    """Angle (deg) the sensor turned about the plane's normal: a fixed field vector seen from a sensor
    turning by +theta turns by -theta in the sensor's frame. Unwrapped along the trace, so turns of 360 deg
    and more count; the endpoints are the still means."""
    phi = np.unwrap(np.arctan2(inplane[:, 1], inplane[:, 0]))
    return float(-np.degrees(phi[-1] - phi[0]))


#: Bootstrap resamples for the ellipse method's standard deviation (seeded: the same file, the same figure).
_BOOTSTRAP = 40


def _ellipse_angle(xy: FloatArray) -> tuple[float, float] | None:
    """Angle turned from a raw in-plane trace, and its bootstrap sd (the still means stay the endpoints)."""
    ellipse = _ellipse_fit(xy)
    if ellipse is None:
        return None
    rng = np.random.default_rng(0)
    inner = np.arange(1, len(xy) - 1)
    angles = []
    for _ in range(_BOOTSTRAP):
        refit = _ellipse_fit(xy[np.r_[0, rng.choice(inner, size=len(inner)), len(xy) - 1]])
        if refit is not None:
            angles.append(_turned(_on_circle(xy, refit)))
    sd = float(np.std(angles, ddof=1)) if len(angles) > 2 else float("nan")
    return _turned(_on_circle(xy, ellipse)), sd


def rotation_angle(field_rows: FloatArray, axis: int, accel: Calibration | None = None,
                   mag: Calibration | None = None) -> RotationAngle | str:
    """The angle turned about sensor ``axis`` during a rotation dataset, or why it cannot be measured.

    ``field_rows`` (n, 6): raw accelerometer and magnetometer counts of the rotation dataset's rows (first
    and last: the still means). With the unit's calibrations the calibrated vectors are used; without,
    each field's in-plane trace is centred and scaled by an ellipse fit over the rotation (the file alone).
    The accelerometer measures rotations about horizontal axes, the magnetometer the one about the
    vertical (its horizontal component turns); a rotation about an axis parallel to both fields cannot
    be measured.
    """
    j, k = _PLANE[axis]
    best: str = "the field rows hold too few samples to follow the rotation"
    if len(field_rows) < 3:
        return best
    for name, cols, cal in (("accel", slice(0, 3), accel), ("mag", slice(3, 6), mag)):
        raw = np.asarray(field_rows[:, cols], dtype=float)
        if not np.all(np.isfinite(raw)):
            best = f"the {name} columns hold non-finite values"
            continue
        if cal is not None:
            K, b = cal
            c = raw @ np.asarray(K, dtype=float).T - np.asarray(b, dtype=float)
            ends = c[[0, -1]]
            share = float(np.min(np.hypot(ends[:, j], ends[:, k]) / np.linalg.norm(ends, axis=1)))
            inplane = c[:, [j, k]]
            method = "calibrated"
        else:
            # Without a calibration only the accelerometer's share is known well (its bias is a few % of g).
            ends = raw[[0, -1]]
            share = float(np.min(np.hypot(ends[:, j], ends[:, k]) / np.linalg.norm(ends, axis=1)))
            if name == "mag":
                share = 1.0  # the bias dominates raw counts; the ellipse fit decides
            inplane = raw[:, [j, k]]
            method = "ellipse"
        needed = ACCEL_PERPENDICULAR if name == "accel" else MIN_PERPENDICULAR
        if share < needed:
            best = (f"the {name} field is {share:.2f} perpendicular to the rotation axis (needs {needed}): "
                    "the rotation hardly turns it")
            continue
        if method == "calibrated":
            return RotationAngle(_turned(inplane), name, share, method)
        got = _ellipse_angle(inplane)
        if got is None:
            best = f"the {name} trace in the plane of the rotation is not an ellipse"
            continue
        return RotationAngle(got[0], name, share, method, got[1])
    return best


def wrap_deg(angle: float) -> float:
    """An angle difference into (-180, 180]."""
    return float(180.0 - (180.0 - angle) % 360.0)


# -- pose consistency ------------------------------------------------------------------------------------

def predicted_gravity(poses_deg: FloatArray, mounting: FloatArray) -> FloatArray:
    """Unit vectors (N, 3): the specific force of a still sensor (up) in the sensor frame at each pose."""
    up = np.array([0.0, 0.0, 1.0])
    return np.array([sensor_to_world(p[0], p[1], p[2], mounting).T @ up for p in np.asarray(poses_deg)])


@dataclass(frozen=True)
class PoseConsistency:
    angles_deg: FloatArray  # (N,) angle between calibrated and predicted gravity per pose
    worst_deg: float
    worst_pose: int
    rms_deg: float
    #: Rotation ``S`` of the unit in its slot (sensor axes -> configured sensor axes) that best explains the
    #: measured directions, and the residual angles once it is applied.
    rotation: FloatArray
    rotation_deg: float
    residual_rms_deg: float


def angle_between_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    """The angle between vectors, row by row (deg; any lengths)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.asarray(np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1))), dtype=float)


def pose_consistency(measured: FloatArray, predicted: FloatArray) -> PoseConsistency:
    """Compare calibrated accelerometer vectors (N, 3) with predicted gravity directions (N, 3)."""
    m = measured / np.linalg.norm(measured, axis=1, keepdims=True)
    angles = angle_between_deg(m, predicted)
    # Wahba's problem: the rotation Q with m_i ~ Q p_i (Kabsch, proper rotation). A unit seated rotated by
    # S reads g = S^T p, so S = Q^T.
    U, _, Vt = np.linalg.svd(predicted.T @ m)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    Q = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    S = Q.T
    resid = angle_between_deg(m, predicted @ Q.T)
    worst = int(np.argmax(angles))
    return PoseConsistency(
        angles_deg=angles, worst_deg=float(angles[worst]), worst_pose=worst,
        rms_deg=float(np.sqrt(np.mean(angles**2))), rotation=S,
        rotation_deg=float(np.degrees(np.arccos(np.clip((np.trace(S) - 1) / 2, -1, 1)))),
        residual_rms_deg=float(np.sqrt(np.mean(resid**2))),
    )


def _right_angle_rotations() -> list[FloatArray]:
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            R = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs, strict=True)):
                R[row, col] = -1.0 if s else 1.0
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


_RIGHT_ANGLES = _right_angle_rotations()


def describe_rotation(S: FloatArray) -> str:
    """``S`` in words: the nearest whole-quarter-turn rotation if it is close, else its axis and angle."""
    nearest = min(_RIGHT_ANGLES, key=lambda R: float(np.linalg.norm(R - S)))
    off = float(np.degrees(np.arccos(np.clip((np.trace(nearest.T @ S) - 1) / 2, -1, 1))))
    R = nearest if off < 10.0 else S
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    if angle < 1e-6:
        return "not rotated"
    if angle > 179.0:
        axis = np.sqrt(np.clip((np.diag(R) + 1) / 2, 0, None))
        i = int(np.argmax(axis))
        axis = (R[:, i] + np.eye(3)[i]) / 2
    else:
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    axis = axis / np.linalg.norm(axis)
    if np.max(np.abs(axis)) > 0.999:
        i = int(np.argmax(np.abs(axis)))
        sign = "+" if axis[i] > 0 else "-"
        words = f"{angle:.0f} deg about its {sign}{'xyz'[i]} axis"
    else:
        words = f"{angle:.1f} deg about the axis {np.round(axis, 2).tolist()}"
    return words if R is nearest else words + " (not a whole quarter turn)"


# -- the clock -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PeriodEstimate:
    period_s: float
    sd_s: float
    marks: int
    span_s: float


def sample_period(seq: FloatArray, t_s: FloatArray) -> PeriodEstimate | None:
    """The sample period as the slope of the station clock against the device's sequence numbers at the
    segment marks (least squares), with its standard deviation; None with fewer than 3 distinct marks."""
    seq = np.asarray(seq, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if len(np.unique(seq)) < 3:
        return None
    s0 = seq - seq.mean()
    sxx = float(s0 @ s0)
    slope = float(s0 @ (t - t.mean()) / sxx)
    resid = t - t.mean() - slope * s0
    dof = max(len(seq) - 2, 1)
    sd = float(np.sqrt(resid @ resid / dof / sxx))
    return PeriodEstimate(slope, sd, len(seq), float(t.max() - t.min()))
