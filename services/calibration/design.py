"""A routine's accuracy before it runs: every parameter's standard deviation from the routine's design.

Accelerometer and magnetometer (eq. 6, the diagonal model as the solver fits it). At static pose ``i``
a still sensor sees the field ``m d_i`` (``d_i`` the field's direction in the sensor frame) and
averages ``N_i`` samples of white noise of ``sd`` per axis (output units). With ``u_i = K^-1 (m d_i + b)``
the residual's Jacobian at the truth is ``J_i = [-d_ia u_ia (a = x, y, z), d_ia (a = x, y, z)]``
(``_uncertainty.field_jacobian``) and the residual's noise is ``-d_i . dc_i``, of variance
``sd^2 / N_i``. The fit is unweighted least squares, so the parameters' covariance is the sandwich

    cov = (J^T J)^-1 J^T diag(sd^2 / N_i) J (J^T J)^-1

which is the inverse Fisher information ``(sum_i N_i / sd^2 J_i^T J_i)^-1`` when every pose has the
same dwell. Gains are evaluated at the nominal gain and bias (``b = 0`` unless given: ``Nominal``).

Gyroscope (eq. 7-8). ``k = r / S`` with ``S = T sum_t (u_t - ubar_t)``; white noise of ``sd`` (deg/s)
per sample over ``n`` rotation samples and still windows of ``n0`` and ``n1`` samples gives
(``gyro.integral_sd``)

    sd(k) / |k| = T sd sqrt(n + (n/2)^2 (1/n0 + 1/n1)) / |r|.

The gyro bias is the gain times the mean of every still window's mean (``GyroFitter._record``); its
white-noise sd is ``sd sqrt(sum_j 1/n_j) / W`` over the ``W`` windows. The record gives no bias sd
(the bias drifts, which white noise does not describe); the prediction gives the noise part.

Excitation. A sensor axis whose field component spans less than half the field's range over the
static poses is poorly determined; a gyro rotation about an axis near gravity leaves the accelerometer's
view fixed and one near the Earth field the magnetometer's, so its independent angle check has little
to measure (the report left pan out of its grid because the UK's 70 deg inclination makes the field
nearly vertical).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.limits import Limits, SensorLimits
from shared.sensor_model import FloatArray

AXES = "xyz"
#: A sensor axis whose field component spans less than this over the static poses (fraction of the
#: field's magnitude; a full turn towards and away spans 2) is poorly excited.
SPAN_MIN = 1.0
#: A rotation that turns a field by less than this share of its magnitude (the sine of the angle between
#: the field and the rotation axis) gives its angle check little to measure.
TURN_MIN = 0.5


@dataclass(frozen=True)
class StaticPose:
    """One static pose (a grid pose, or a rotation's still window used as one): the sensor's orientation
    (sensor -> world) and how many samples its mean averages."""

    R_world_sensor: FloatArray
    samples: int
    label: str = ""


@dataclass(frozen=True)
class Rotation:
    """One gyro rotation: about sensor ``axis`` (0, 1, 2) by ``angle_deg``, ``samples`` while it turns and
    still windows of ``still_before`` and ``still_after`` samples; ``axis_world`` is the rotation axis in
    the world frame (for the excitation check)."""

    axis: int
    angle_deg: float
    samples: int
    still_before: int
    still_after: int
    axis_world: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    label: str = ""
    #: The sensor's orientation (sensor -> world) as the rotation starts, for the predicted budget
    #: (``ideal.py``: the fields the accelerometer and magnetometer see turn from there).
    R_start: FloatArray | None = None


@dataclass(frozen=True)
class Noise:
    """White noise per sample (output units) and the sample rate: the simulated units' by default
    (``stations/sim/truth.py``: MPU-9250 accelerometer and gyroscope, HMC5883L magnetometer, 256 Hz)."""

    accel_mps2: float = 0.033
    mag: float = 0.006
    gyro_dps: float = 0.11
    rate_hz: float = 256.0


@dataclass(frozen=True)
class SensorPrediction:
    """Predicted sd of each diagonal gain (output units per count) and bias (output units)."""

    gain: tuple[float, float, float]
    bias: tuple[float, float, float]
    gain_nominal: tuple[float, float, float]

    def gain_rel(self) -> tuple[float, float, float]:
        g = [s / abs(k) if k else float("nan") for s, k in zip(self.gain, self.gain_nominal, strict=True)]
        return g[0], g[1], g[2]


@dataclass(frozen=True)
class Prediction:
    accel: SensorPrediction
    mag: SensorPrediction
    gyro: SensorPrediction
    #: What the routine leaves poorly excited at this site, one sentence each.
    excitation: list[str]
    #: Each sensor axis's field component span over the static poses (fraction of the field).
    span: dict[str, tuple[float, float, float]]
    #: Per rotation: the share of gravity and of the Earth field it turns (sine of their angle to its axis).
    turn: list[tuple[str, float, float]]

    def as_json(self) -> dict[str, dict[str, list[float]]]:
        """``{"accel"|"mag"|"gyro": {"gain": [3], "bias": [3]}}`` in calibration.json's units."""
        return {k: {"gain": list(p.gain), "bias": list(p.bias)}
                for k, p in (("accel", self.accel), ("mag", self.mag), ("gyro", self.gyro))}


def field_world(inclination_deg: float, azimuth_deg: float = 0.0) -> FloatArray:
    """Unit Earth-field direction in the world frame (x, y, z up; ``shared/kinematics.py``): inclination
    below the horizontal, its horizontal part ``azimuth_deg`` from x towards y."""
    inc, az = np.radians(inclination_deg), np.radians(azimuth_deg)
    return np.array([np.cos(inc) * np.cos(az), np.cos(inc) * np.sin(az), -np.sin(inc)])


def directions(poses: Sequence[StaticPose], world: FloatArray) -> FloatArray:
    """The unit field direction in the sensor frame at every pose, (N, 3)."""
    w = np.asarray(world, dtype=float) / np.linalg.norm(world)
    return np.array([p.R_world_sensor.T @ w for p in poses])


def field_covariance(d: FloatArray, samples: FloatArray, m: float, gain: FloatArray, noise_sd: float,
                     bias: FloatArray | None = None) -> FloatArray:
    """Covariance (6, 6) of the diagonal eq. 6 fit (gains, then biases) for unit field directions ``d``
    (N, 3), ``samples`` (N,) averaged per pose, field magnitude ``m``, nominal gains ``gain`` (3,) and
    bias ``bias`` (3,; 0 by default), white noise ``noise_sd`` per sample (output units): the module
    doc's sandwich."""
    d = np.asarray(d, dtype=float)
    gain = np.asarray(gain, dtype=float)
    b = np.zeros(3) if bias is None else np.asarray(bias, dtype=float)
    u = (m * d + b) / gain  # raw counts of a perfect sensor (eq. 1 inverted)
    J = np.concatenate([-d * u, d], axis=1)
    var = noise_sd**2 / np.asarray(samples, dtype=float)
    info = J.T @ J
    inv = np.linalg.pinv(info)
    return np.asarray(inv @ (J.T * var) @ J @ inv, dtype=float)


def field_prediction(poses: Sequence[StaticPose], world: FloatArray, m: float, gain: Sequence[float],
                     noise_sd: float, bias: Sequence[float] = (0.0, 0.0, 0.0)) -> SensorPrediction:
    d = directions(poses, world)
    cov = field_covariance(d, np.array([p.samples for p in poses], dtype=float), m, np.asarray(gain, float),
                           noise_sd, np.asarray(bias, dtype=float))
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if len(poses) <= 6:  # as many poses as parameters: the fit itself cannot estimate its sd
        sd[:] = np.nan
    return SensorPrediction(gain=(sd[0], sd[1], sd[2]), bias=(sd[3], sd[4], sd[5]),
                            gain_nominal=(float(gain[0]), float(gain[1]), float(gain[2])))


def gyro_gain_rel_sd(rotation: Rotation, noise_dps: float, rate_hz: float) -> float:
    """``sd(k) / |k|`` of eq. 7 for one rotation (module doc)."""
    n = rotation.samples
    weight = n + (n / 2) ** 2 * (1 / rotation.still_before + 1 / rotation.still_after)
    return float(noise_dps / rate_hz * np.sqrt(weight) / abs(rotation.angle_deg))


def gyro_prediction(rotations: Sequence[Rotation], noise_dps: float, rate_hz: float,
                    gain: Sequence[float]) -> SensorPrediction:
    """Per axis the gain sd of its rotation (NaN for an axis no rotation turns; the last rotation of an
    axis is the one the fit uses) and the bias's white-noise sd from every still window."""
    gains = [float("nan")] * 3
    for r in rotations:
        gains[r.axis] = gyro_gain_rel_sd(r, noise_dps, rate_hz) * abs(gain[r.axis])
    counts = [n for r in rotations for n in (r.still_before, r.still_after)]
    bias_sd = noise_dps * float(np.sqrt(sum(1 / n for n in counts))) / len(counts) if counts else float("nan")
    return SensorPrediction(gain=(gains[0], gains[1], gains[2]), bias=(bias_sd, bias_sd, bias_sd),
                            gain_nominal=(float(gain[0]), float(gain[1]), float(gain[2])))


#: The simulated units' raw counts per g (accelerometer), per field unit (magnetometer) and per deg/s
#: (gyroscope): ``stations/sim/truth.py`` UnitSpread.
_SIM_ACCEL_COUNTS_PER_G = 16384.0
_SIM_MAG_COUNTS_PER_FIELD = 534.0
_SIM_GYRO_COUNTS_PER_DPS = 65.5


@dataclass(frozen=True)
class Nominal:
    """Nominal diagonal gains (output units per count) the sd are scaled by, the simulated units' by
    default, and the accelerometer's and magnetometer's bias (output units, 0 by default): a bias that is
    a large share of the field (a magnetometer's hard iron of 0.3 field units) tilts eq. 6's geometry and
    moves the sd by up to ~15 %."""

    accel: tuple[float, float, float] = (9.81 / _SIM_ACCEL_COUNTS_PER_G,) * 3
    mag: tuple[float, float, float] = (1 / _SIM_MAG_COUNTS_PER_FIELD,) * 3
    gyro: tuple[float, float, float] = (1 / _SIM_GYRO_COUNTS_PER_DPS,) * 3
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @staticmethod
    def from_limits(limits: Limits | None, gravity_mps2: float = 9.81) -> Nominal:
        """The product's nominal gains (``gain_nominal``, else the middle of its gain window); the
        simulated units' where it gives none (the accelerometer's scaled to the site's gravity)."""
        sim = Nominal(accel=(gravity_mps2 / _SIM_ACCEL_COUNTS_PER_G,) * 3)
        if limits is None:
            return sim

        def gain(lim: SensorLimits, default: tuple[float, float, float]) -> tuple[float, float, float]:
            if lim.gain_nominal is not None:
                return (lim.gain_nominal,) * 3
            w = lim.gain
            if w.low is not None and w.high is not None and w.low > 0:
                return ((w.low + w.high) / 2,) * 3
            return default

        return Nominal(accel=gain(limits.accel, sim.accel), mag=gain(limits.mag, sim.mag),
                       gyro=gain(limits.gyro, sim.gyro))


def parameter_ratios(pred: Prediction, limits: Limits) -> list[dict[str, object]]:
    """Every parameter with a ceiling on it (``gain_sd_max_rel``, ``bias_sd_max``) as ``{parameter, sd, limit,
    ratio}``, ``ratio`` its predicted sd over the ceiling; where a sensor has no ceiling on its gains, its gain
    tolerance (half the gain window) takes its place. A parameter predicted NaN (a refused fit) has ratio NaN."""
    out: list[dict[str, object]] = []
    for kind, p in (("accel", pred.accel), ("mag", pred.mag), ("gyro", pred.gyro)):
        lim: SensorLimits = getattr(limits, kind)
        for a in range(3):
            candidates: list[tuple[str, float, float | None]] = []
            k = abs(p.gain_nominal[a])
            if lim.gain_sd_max_rel is not None:
                candidates.append((f"{kind}.gain_{AXES[a]}", p.gain[a], lim.gain_sd_max_rel * k))
            else:
                w = lim.gain_window()
                if w.low is not None and w.high is not None:
                    candidates.append((f"{kind}.gain_{AXES[a]} (tolerance)", p.gain[a], (w.high - w.low) / 2))
            if lim.bias_sd_max is not None:
                candidates.append((f"{kind}.bias_{AXES[a]}", p.bias[a], lim.bias_sd_max))
            for name, sd, limit in candidates:
                if limit is None or limit <= 0:
                    continue
                out.append({"parameter": name, "sd": float(sd), "limit": float(limit), "ratio": float(sd / limit)})
    return out


def worst_parameter(pred: Prediction, limits: Limits) -> dict[str, object] | None:
    """The parameter whose predicted sd comes closest to (or beyond) the product's ceiling on it
    (``parameter_ratios``), as ``{parameter, sd, limit, ratio}``. None: no limit, or nothing predicted."""
    best: dict[str, object] | None = None
    for r in parameter_ratios(pred, limits):
        ratio = float(r["ratio"])  # type: ignore[arg-type]
        if np.isfinite(ratio) and (best is None or ratio > float(best["ratio"])):  # type: ignore[arg-type]
            best = r
    return best


def predict(poses: Sequence[StaticPose], rotations: Sequence[Rotation], noise: Noise, gravity_mps2: float,
            inclination_deg: float, azimuth_deg: float = 0.0, mag_field: float = 1.0,
            nominal: Nominal | None = None) -> Prediction:
    """Every parameter's predicted sd, and what this site leaves poorly excited (module doc)."""
    nominal = nominal or Nominal()
    up = np.array([0.0, 0.0, 1.0])  # a still accelerometer reads +g up
    earth = field_world(inclination_deg, azimuth_deg)
    accel = field_prediction(poses, up, gravity_mps2, nominal.accel, noise.accel_mps2, nominal.accel_bias)
    mag = field_prediction(poses, earth, mag_field, nominal.mag, noise.mag, nominal.mag_bias)
    gyro = gyro_prediction(rotations, noise.gyro_dps, noise.rate_hz, nominal.gyro)
    notes: list[str] = []
    span: dict[str, tuple[float, float, float]] = {}
    for name, world in (("accel", up), ("mag", earth)):
        if not poses:
            continue
        d = directions(poses, world)
        s = d.max(axis=0) - d.min(axis=0)
        span[name] = (float(s[0]), float(s[1]), float(s[2]))
        what = "gravity" if name == "accel" else f"the Earth field (inclination {inclination_deg:.1f} deg)"
        for a in range(3):
            if s[a] < SPAN_MIN:
                notes.append(f"{name} {AXES[a]}: the static poses turn sensor {AXES[a]} through only {s[a]:.2f} of "
                             f"{what}'s range (full coverage spans 2.00, at least {SPAN_MIN:.2f} wanted); its gain "
                             "and bias are poorly determined. Add poses that turn it towards and away from the field.")
    turn: list[tuple[str, float, float]] = []
    for r in rotations:
        ax = np.asarray(r.axis_world, dtype=float) / np.linalg.norm(r.axis_world)
        g_turn = float(np.linalg.norm(np.cross(ax, up)))
        f_turn = float(np.linalg.norm(np.cross(ax, earth)))
        label = r.label or f"rotation {AXES[r.axis]}"
        turn.append((label, g_turn, f_turn))
        if g_turn < TURN_MIN and f_turn < TURN_MIN:
            notes.append(f"{label}: its axis is near vertical, so gravity does not turn ({g_turn:.2f} of it across the "
                         f"axis) and at inclination {inclination_deg:.1f} deg the Earth field turns by only "
                         f"{f_turn:.2f} of its magnitude: the rotation-angle check has little to measure (its sd "
                         f"grows about {1 / max(f_turn, 1e-3):.1f}x). Rotate about a horizontal axis, or accept a "
                         "weaker check.")
    return Prediction(accel=accel, mag=mag, gyro=gyro, excitation=notes, span=span, turn=turn)
