"""A routine's uncertainty budget before it runs: the real fits on the ideal datasets it would record.

Every term of a record's budget depends on the routine's design (its poses, sample counts, rotations) and
the sensors' noise, not on the noise's draw: the noise term is a sandwich of the design's Jacobian and the
stated noise, the measured turn's uncertainty a push of the still means' noise and the accelerometer's
covariance through the angle, and so on. So the prediction builds the datasets a nominal unit would give
on the routine, noise-free but stated with the sensors' noise (the per-pose spread the station measures,
the still means' sample counts), and hands them to the very fitters the solver runs. What they state is
the predicted budget; only the misfit (zero for an ideal unit) and the drift (the unit's own) are left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.calibration.design import Noise, Nominal, Rotation, StaticPose, directions, field_world
from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob
from services.calibration.rotations import RigAccuracy, eq7_rotations
from services.calibration.turn import FieldCalibration
from shared.calibration import gain_and_bias
from shared.records import SensorCalibration
from shared.sensor_model import FloatArray, GainModel, SensorKind
from shared.unit_dataset import GyroDataset


@dataclass(frozen=True)
class IdealUnit:
    """A nominal unit: diagonal gains (output units per count), biases (output units), white noise per
    sample (output units), the field magnitudes and their uncertainties, and the sample rate."""

    accel_gain: FloatArray
    mag_gain: FloatArray
    gyro_gain: FloatArray
    accel_bias: FloatArray
    mag_bias: FloatArray
    accel_noise: float
    mag_noise: float
    gyro_noise: float
    gravity: float
    gravity_sd: float
    mag_field: float
    rate_hz: float


@dataclass(frozen=True)
class IdealRotation:
    """One rotation as the routine runs it: about sensor ``axis`` by ``angle_deg`` (signed), ``samples``
    while it turns, still windows of ``still`` samples each, starting at orientation ``R_start``
    (sensor -> world)."""

    axis: int
    angle_deg: float
    samples: int
    still: int
    R_start: FloatArray


@dataclass(frozen=True)
class PredictedSensor:
    """Per term (and ``total``): the standard uncertainty of each diagonal gain and each bias."""

    terms: dict[str, tuple[FloatArray, FloatArray]]
    refused: str = ""

    @property
    def total(self) -> tuple[FloatArray, FloatArray]:
        """The combined standard uncertainty of the diagonal gains and the biases (NaN if refused)."""
        if not self.terms:
            return np.full(3, np.nan), np.full(3, np.nan)
        gain = np.sqrt(sum(np.asarray(g, dtype=float) ** 2 for g, _ in self.terms.values()))
        bias = np.sqrt(sum(np.asarray(b, dtype=float) ** 2 for _, b in self.terms.values()))
        return np.asarray(gain, dtype=float), np.asarray(bias, dtype=float)


def _sensor(cal: SensorCalibration) -> PredictedSensor:
    terms = {}
    for t in cal.quality.uncertainty_budget:
        g = np.asarray(t.gain, dtype=float)
        terms[t.name] = (np.diag(g) if g.ndim == 2 else g, np.asarray(t.bias, dtype=float))
    return PredictedSensor(terms)


def _rotation_dataset(r: IdealRotation, unit: IdealUnit, up: FloatArray, earth: FloatArray) -> GyroDataset:
    """The rows a nominal unit records on one rotation: a smooth turn about its own axis ``r.axis``."""
    T = 1.0 / unit.rate_hz
    t = (np.arange(r.samples) + 0.5) / r.samples
    theta = np.radians(r.angle_deg) * (1 - np.cos(np.pi * np.r_[0.0, t, 1.0])) / 2
    omega = np.zeros((r.samples, 3))
    omega[:, r.axis] = np.degrees(np.diff(np.radians(r.angle_deg) * (1 - np.cos(np.pi * np.r_[0.0, t])) / 2)) / T
    gyro = np.vstack([np.zeros(3), omega, np.zeros(3)]) / unit.gyro_gain
    # the body turns about its own axis: R = R_start rot(axis, theta), every row at once
    c, s = np.cos(theta), np.sin(theta)
    i, j = [(1, 2), (2, 0), (0, 1)][r.axis]
    turn = np.tile(np.eye(3), (len(theta), 1, 1))
    turn[:, i, i], turn[:, i, j], turn[:, j, i], turn[:, j, j] = c, -s, s, c
    R = np.einsum("ab,nbc->nac", r.R_start, turn)
    a = (unit.gravity * np.einsum("nba,b->na", R, up) + unit.accel_bias) / unit.accel_gain
    m = (unit.mag_field * np.einsum("nba,b->na", R, earth) + unit.mag_bias) / unit.mag_gain
    fields = np.hstack([a, m])
    still_sd = np.r_[unit.accel_noise / unit.accel_gain, unit.mag_noise / unit.mag_gain]
    return GyroDataset(axis=r.axis, raw=gyro, angle_deg=r.angle_deg, period_s=T,
                       noise_sd=np.full(3, unit.gyro_noise) / unit.gyro_gain, field_raw=fields,
                       still_counts=(r.still, r.still), field_still_sd=np.vstack([still_sd, still_sd]))


@dataclass(frozen=True)
class IdealPrediction:
    accel: PredictedSensor
    mag: PredictedSensor
    gyro: PredictedSensor


def predict_budget(directions_up: FloatArray, directions_earth: FloatArray, samples: Sequence[int],
                   rotations: Sequence[IdealRotation], unit: IdealUnit, up: FloatArray, earth: FloatArray,
                   field_model: GainModel = GainModel.FULL, gyro_model: GainModel = GainModel.FULL,
                   rig: RigAccuracy | None = None) -> IdealPrediction:
    """The budget the solver would state for a nominal unit on this routine (module doc).

    ``directions_up`` and ``directions_earth`` (N, 3): gravity's (up) and the Earth field's unit direction in
    the sensor frame at every static pose, each averaging ``samples[i]`` samples."""
    n = np.asarray(samples, dtype=float)
    out: dict[str, PredictedSensor] = {}
    cals: dict[str, FieldCalibration | None] = {"accel": None, "mag": None}
    fitter = FieldFitter()
    for name, d, K, b, noise, m, m_sd in (
            ("accel", directions_up, unit.accel_gain, unit.accel_bias, unit.accel_noise, unit.gravity, unit.gravity_sd),
            ("mag", directions_earth, unit.mag_gain, unit.mag_bias, unit.mag_noise, unit.mag_field, 0.0)):
        raw = (m * np.asarray(d, dtype=float) + b) / K
        sd = np.tile(noise / K, (len(raw), 1))
        job = FieldJob(SensorKind(name), raw, field=m, model=field_model, pose_sd=sd, pose_n=n, field_sd=m_sd,
                       field_source="as the fit states it")
        (got,) = fitter.fit_outcomes([job])
        if isinstance(got.result, SensorCalibration) and got.direction_cov is not None:
            out[name] = _sensor(got.result)
            Kf, bf = gain_and_bias(got.result)
            cals[name] = FieldCalibration(Kf, bf, field_model, got.direction_cov)
        else:
            out[name] = PredictedSensor({}, refused=getattr(got.result, "reason", "refused"))
    datasets = {r.axis: _rotation_dataset(r, unit, up, earth) for r in rotations}
    if datasets:
        rots, _ = eq7_rotations(datasets, cals["accel"], cals["mag"], rig or RigAccuracy())
        model = gyro_model if sorted(rots) == [0, 1, 2] else GainModel.DIAGONAL
        (g,) = GyroFitter().fit([GyroJob(rots, model=model)])
        out["gyro"] = _sensor(g) if isinstance(g, SensorCalibration) else PredictedSensor(
            {}, refused=getattr(g, "reason", "refused"))
    else:
        out["gyro"] = PredictedSensor({}, refused="the routine has no gyro rotation")
    return IdealPrediction(out["accel"], out["mag"], out["gyro"])


def routine_budget(poses: Sequence[StaticPose], rotations: Sequence[Rotation], noise: Noise, gravity_mps2: float,
                   gravity_sd_mps2: float, inclination_deg: float, azimuth_deg: float, nominal: Nominal,
                   field_model: GainModel = GainModel.FULL, mag_field: float = 1.0) -> IdealPrediction:
    """The budget a nominal unit would be given on a routine (``design.predict``'s poses and rotations; each
    rotation with its starting orientation), as the line fits it (the full model by default)."""
    up = np.array([0.0, 0.0, 1.0])
    earth = field_world(inclination_deg, azimuth_deg)
    unit = IdealUnit(
        accel_gain=np.asarray(nominal.accel, dtype=float), mag_gain=np.asarray(nominal.mag, dtype=float),
        gyro_gain=np.asarray(nominal.gyro, dtype=float), accel_bias=np.asarray(nominal.accel_bias, dtype=float),
        mag_bias=np.asarray(nominal.mag_bias, dtype=float), accel_noise=noise.accel_mps2, mag_noise=noise.mag,
        gyro_noise=noise.gyro_dps, gravity=gravity_mps2, gravity_sd=gravity_sd_mps2, mag_field=mag_field,
        rate_hz=noise.rate_hz)
    ideal_rotations = [IdealRotation(r.axis, r.angle_deg, r.samples, min(r.still_before, r.still_after), r.R_start)
                       for r in rotations if r.R_start is not None]
    return predict_budget(directions(poses, up), directions(poses, earth), [p.samples for p in poses],
                          ideal_rotations, unit, up, earth, field_model=field_model)
