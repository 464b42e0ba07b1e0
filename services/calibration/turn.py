"""The angle a gyro rotation really turned, and the axis it turned about, measured against a field.

Eq. 7 needs the rotation angle ``r``. A servo's potentiometer is not linear, so the angle commanded is not
the angle turned (0.2-0.4 deg over 180 deg here, 1-2e-3 of the gain). For a rotation about an axis the
field is not parallel to, the field turns in the sensor's frame by the same angle the other way: gravity
for a horizontal axis (the accelerometer), the Earth field's horizontal part for the vertical one (the
magnetometer, with a larger uncertainty: only part of that field turns, and the magnetometer is noisier).

With the unit's own calibration of that sensor, the calibrated vectors of the dataset's rows (first and
last: the still means) are projected on the plane perpendicular to the rotation's sensor axis; the angle
turned is the change of their direction from the first row to the last, unwrapped along the rows so that
turns beyond 180 deg count. Only the still means fix the angle (the rows between only count whole turns),
so an acceleration during the move (a sensor off the axis) does not enter it.

Its uncertainty, to first order, from (a) the still means' noise and (b) the calibration's own uncertainty
(the covariance of its parameters from the terms that are random between poses): both pushed through the
angle numerically. A uniform error of the field magnitude scales every vector and turns none.

The axis: the calibrated vectors of the rows lie on a circle about the rotation axis, so the axis is the
normal of the best plane through them (the least spread direction of the centred rows); its uncertainty
is the out-of-plane scatter over the in-plane spread, and the calibration's, as above.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.calibration._theta import gains_of, theta_of
from shared.sensor_model import FloatArray, GainModel

#: The two sensor axes spanning the plane perpendicular to each rotation axis, right-handed.
PLANE = {0: (1, 2), 1: (2, 0), 2: (0, 1)}
#: Smallest share of a field perpendicular to the rotation axis for each sensor to measure the turn.
MIN_SHARE = {"accel": 0.5, "mag": 0.2}


@dataclass(frozen=True)
class FieldCalibration:
    """One sensor's eq. 1 calibration and the covariance of its parameters (theta order: diagonal gains,
    off-diagonal gains of the full model, bias), from the terms random between poses."""

    K: FloatArray
    b: FloatArray
    model: GainModel
    cov: FloatArray | None = None

    def theta(self) -> FloatArray:
        return np.asarray(theta_of(self.K[None], self.b[None], self.model)[0], dtype=float)


@dataclass(frozen=True)
class MeasuredTurn:
    angle_deg: float
    #: Standard uncertainty of the angle from the still means' noise and from the calibration.
    noise_sd_deg: float
    calibration_sd_deg: float
    sensor: str  # accel or mag
    #: Share of the field perpendicular to the rotation axis (1: ideal).
    share: float
    #: The rotation axis in the calibrated sensor frame (unit; its component along the named axis > 0) and
    #: the covariance of its direction (3x3, rad^2: perpendicular to it).
    axis_vector: FloatArray
    axis_cov: FloatArray

    @property
    def sd_deg(self) -> float:
        return float(np.hypot(self.noise_sd_deg, self.calibration_sd_deg))


def _turned_deg(c: FloatArray, n: FloatArray) -> FloatArray:
    """Angle (deg) the sensor turned about the unit axis ``n``: a fixed field seen from a sensor turning by
    +theta turns by -theta in its frame. The field's part along the axis stays put, so the angle is taken in
    the plane perpendicular to ``n``; unwrapped along the rows, the ends are the still means. A stack:
    rows ``c`` (B, N, 3) and axes ``n`` (B, 3) give (B,) angles."""
    p = c - (c @ n[:, :, None]) * n[:, None, :]
    e1 = p[:, 0] / np.linalg.norm(p[:, 0], axis=-1, keepdims=True)
    e2 = np.cross(n, e1)
    phi = np.unwrap(np.arctan2((p @ e2[:, :, None])[..., 0], (p @ e1[:, :, None])[..., 0]), axis=-1)
    return np.asarray(-np.degrees(phi[:, -1] - phi[:, 0]), dtype=float)


def _scatter(c: FloatArray) -> FloatArray:
    """The rows' scatter matrix about their mean: (B, N, 3) give (B, 3, 3). Calibrating the rows by ``K``
    turns it into ``K S K^T`` (the bias cancels), so a perturbed calibration's plane needs no rows."""
    centred = c - c.mean(axis=1, keepdims=True)
    return np.asarray(np.swapaxes(centred, 1, 2) @ centred, dtype=float)


def _normal(S: FloatArray, rows: int, axis: int) -> tuple[FloatArray, FloatArray]:
    """The rotation axis as the normal of the plane through the calibrated rows (of scatter ``S``), and its
    direction's covariance (3x3): the rows' scatter off the plane over their spread along each in-plane
    direction (a half turn spreads less across its chord than along it, so the axis is less sure in that
    direction). A stack: scatters (B, 3, 3) of ``rows`` rows give axes (B, 3) and covariances (B, 3, 3)."""
    eig, vec = np.linalg.eigh(S)  # ascending: the plane's normal first
    sing = np.sqrt(np.clip(eig[:, ::-1], 0.0, None))  # the centred rows' singular values, largest first
    vt = np.swapaxes(vec[:, :, ::-1], 1, 2)
    n = vt[:, 2] * np.where(vt[:, 2, axis] >= 0, 1.0, -1.0)[:, None]
    dof = max(rows - 3, 1)
    out_sd = sing[:, 2] / np.sqrt(dof)  # per-row scatter off the plane
    cov = np.zeros((len(S), 3, 3))
    for k in range(2):
        s, v = sing[:, k], vt[:, k]
        spread = np.divide(out_sd, s, out=np.zeros_like(s), where=s > 0) ** 2
        cov = cov + np.where((s > 0)[:, None, None], spread[:, None, None] * v[:, :, None] * v[:, None, :], np.inf)
    return n, cov


def _end_turn_deg(ends: FloatArray, n: FloatArray, whole_deg: float) -> FloatArray:
    """``_turned_deg`` of rows whose ends are ``ends`` (B, 2, 3) and whose rows between count the turns of
    ``whole_deg``: the ends fix the angle, the rows between only its whole turns, which a small change of
    the ends or the axis leaves alone. (B,) angles; what the uncertainties' differences need."""
    p = ends - (ends @ n[:, :, None]) * n[:, None, :]
    e1 = p[:, 0] / np.linalg.norm(p[:, 0], axis=-1, keepdims=True)
    e2 = np.cross(n, e1)
    turned = -np.degrees(np.arctan2(np.sum(p[:, 1] * e2, axis=-1), np.sum(p[:, 1] * e1, axis=-1)))
    return np.asarray(turned + 360.0 * np.round((whole_deg - turned) / 360.0), dtype=float)


def _along(ends: FloatArray, axis: int) -> FloatArray:
    """The axis of a rotation the field does not turn (it lies along it): the mean direction of its ends.
    A stack: ends (B, 2, 3) give axes (B, 3)."""
    d = ends / np.linalg.norm(ends, axis=-1, keepdims=True)
    n = d.mean(axis=1)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return np.asarray(n * np.where(n[:, axis] >= 0, 1.0, -1.0)[:, None], dtype=float)


def _jacobian(f: Callable[[FloatArray], FloatArray], x: FloatArray, step: FloatArray) -> FloatArray:
    """Central differences of ``f`` at ``x`` (outputs, inputs); ``f`` maps a stack of inputs (M, inputs) to
    its outputs (M, outputs), so every perturbed input is evaluated in one call."""
    E = np.diag(step)
    F = f(np.concatenate([x + E, x - E]))
    return np.asarray(((F[:len(x)] - F[len(x):]) / (2 * step)[:, None]).T, dtype=float)


def _calibrated(raw: FloatArray, theta: FloatArray, model: GainModel) -> FloatArray:
    """Raw rows (N, 3) calibrated by each of a stack of parameters (M, p): (M, N, 3)."""
    return np.asarray(raw @ np.swapaxes(gains_of(theta, model), 1, 2) - theta[:, None, -3:], dtype=float)


def _still_noise(rows: FloatArray) -> FloatArray:
    """Per-sample white-noise sd per axis from second differences of the rows between the still means
    (the trace is smooth at the sample rate), for a dataset that does not carry the still samples' spread."""
    d2 = np.diff(rows[1:-1], n=2, axis=0)
    if len(d2) < 4:
        return np.full(3, np.nan)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return np.asarray(1.4826 * mad / np.sqrt(6.0), dtype=float)


@dataclass(frozen=True)
class AxisReference:
    """A sensor whose field lies along a rotation's axis (gravity, for a turn about the vertical): its still
    means give the axis far more precisely than the other field's trace can."""

    ends: FloatArray  # (2, 3) raw still means before and after
    cal: FieldCalibration
    sem: FloatArray  # (2, 3) their noise, raw counts


def measure_turn(rows: FloatArray, axis: int, sensor: str, cal: FieldCalibration,
                 still_counts: tuple[int, int] | None, still_sd: FloatArray | None = None,
                 reference: AxisReference | None = None) -> MeasuredTurn | str:
    """The turn about sensor ``axis`` seen by one calibrated sensor, or why it cannot be measured.

    ``rows`` (n, 3): that sensor's raw counts along the rotation dataset (first and last: the still means of
    ``still_counts`` samples, whose raw sd per axis is ``still_sd`` (2, 3), if known). The rotation's axis is
    the normal of the plane the calibrated rows turn in, or, with a ``reference``, the direction of the
    field that lies along it."""
    rows = np.asarray(rows, dtype=float)
    if len(rows) < 5 or not np.all(np.isfinite(rows)):
        return f"the {sensor} rows are too few or not finite"
    c = rows @ cal.K.T - cal.b
    j, k = PLANE[axis]
    ends = c[[0, -1]]
    share = float(np.min(np.hypot(ends[:, j], ends[:, k]) / np.linalg.norm(ends, axis=1)))
    if share < MIN_SHARE[sensor]:
        return (f"the {sensor} field is {share:.2f} perpendicular to the rotation axis (needs {MIN_SHARE[sensor]}): "
                "the rotation hardly turns it")
    n_trace, n_cov = (v[0] for v in _normal(_scatter(c[None]), len(rows), axis))
    ref_ends = None if reference is None else reference.ends @ reference.cal.K.T - reference.cal.b
    n = n_trace if ref_ends is None else _along(ref_ends[None], axis)[0]
    angle = float(_turned_deg(c[None], n[None])[0])

    # (a) the still means' noise: each end's raw mean, sd / sqrt(count) per axis (and the reference's)
    sd = np.asarray(still_sd, dtype=float) if still_sd is not None else np.tile(_still_noise(rows), (2, 1))
    counts = np.asarray(still_counts if still_counts is not None else (1, 1), dtype=float)
    sem = sd / np.sqrt(counts)[:, None]
    x = rows[[0, -1]].ravel()
    x_sem = sem.ravel()
    if reference is not None:
        x = np.r_[x, reference.ends.ravel()]
        x_sem = np.r_[x_sem, np.asarray(reference.sem, dtype=float).ravel()]

    def angle_of_ends(v: FloatArray) -> FloatArray:
        ct = v[:, 0:6].reshape(-1, 2, 3) @ cal.K.T - cal.b
        nt = np.broadcast_to(n, (len(v), 3)) if reference is None else \
            _along(v[:, 6:].reshape(-1, 2, 3) @ reference.cal.K.T - reference.cal.b, axis)
        return _end_turn_deg(ct, nt, angle)[:, None]

    if np.all(np.isfinite(x_sem)) and np.all(x_sem > 0):
        g = _jacobian(angle_of_ends, x, np.maximum(x_sem, 1e-9))[0]
        noise_deg = float(np.sqrt(np.sum((g * x_sem) ** 2)))
    else:
        noise_deg = float("nan")

    # (b) the calibrations' uncertainty (the turning sensor's, and the reference's for the axis)
    cal_var, axis_var = 0.0, np.zeros((3, 3))
    parts: list[tuple[FieldCalibration, Callable[[FloatArray], FloatArray]]] = []

    raw_scatter = _scatter(rows[None])[0]
    raw_ends = rows[[0, -1]]

    def own(t: FloatArray) -> FloatArray:
        Kt = gains_of(t, cal.model)
        nt_trace = _normal(Kt @ raw_scatter @ np.swapaxes(Kt, 1, 2), len(rows), axis)[0]
        nt = nt_trace if reference is None else np.broadcast_to(n, (len(t), 3))
        return np.column_stack([_end_turn_deg(_calibrated(raw_ends, t, cal.model), nt, angle), nt_trace])

    parts.append((cal, own))
    if reference is not None:
        ref = reference

        def of_reference(t: FloatArray) -> FloatArray:
            nt = _along(_calibrated(ref.ends, t, ref.cal.model), axis)
            return np.column_stack([_end_turn_deg(np.broadcast_to(ends, (len(t), 2, 3)), nt, angle), nt])

        parts.append((ref.cal, of_reference))
    for which, f in parts:
        if which.cov is None:
            continue
        theta = which.theta()
        cov = np.asarray(which.cov, dtype=float)
        step = np.maximum(np.sqrt(np.clip(np.diag(cov), 0, None)), np.abs(theta) * 1e-9 + 1e-15)
        G = _jacobian(f, theta, step)
        var = G @ cov @ G.T
        cal_var += max(var[0, 0], 0.0)
        if (which is cal) == (reference is None):  # the calibration that gives the axis moves it
            axis_var = axis_var + var[1:, 1:]
    if reference is not None and ref_ends is not None:
        # the reference's noise tilts the axis by its calibrated noise over the field's size (two ends)
        tilt = float(np.linalg.norm(reference.cal.K @ np.asarray(reference.sem, dtype=float)[0])
                     / np.linalg.norm(ref_ends[0]) / np.sqrt(2))
        n_cov = tilt**2 * (np.eye(3) - np.outer(n, n))
    return MeasuredTurn(angle, noise_deg, float(np.sqrt(cal_var)), sensor, share, n, n_cov + axis_var)
