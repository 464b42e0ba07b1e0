"""The simulated units' true sensor parameters and the environment they sit in.

Everything the fake IMU does to a unit's samples is written here, so the truth file is the whole truth:
the gains and biases of eq. 1, and what the fits do not model (gyro bias drift with a warm-up, the
sample-rate error of the unit's oscillator, a unit sitting rotated in its slot).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import Field

from shared.frozen import Frozen
from shared.sensor_model import FloatArray


class SensorTruth(Frozen):
    """``c = K u - b``: the gain matrix (diagonal unless cross-axis terms are set) and bias."""

    gain: list[list[float]]
    bias: list[float]
    noise_sd: float = Field(ge=0, description="white noise per sample, output units")
    range: tuple[int, int]

    @property
    def K(self) -> FloatArray:
        return np.asarray(self.gain, dtype=float)

    @property
    def b(self) -> FloatArray:
        return np.asarray(self.bias, dtype=float)


class UnitTruth(Frozen):
    """One unit. ``gyro.bias`` is the gyro bias when the unit is put in its slot (the start of its run);
    afterwards it drifts: ``b(t) = bias + drift t + warmup (1 - exp(-t / tau)) + random walk``."""

    accel: SensorTruth
    gyro: SensorTruth
    mag: SensorTruth
    #: Linear gyro bias drift, deg/s per s (what eq. 8 interpolates exactly).
    gyro_drift_dps_per_s: list[float] = [0.0, 0.0, 0.0]
    #: Exponential warm-up of the gyro bias (deg/s, reached after a few ``gyro_warmup_tau_s``): a drift
    #: eq. 8's straight line does not follow exactly.
    gyro_warmup_dps: list[float] = [0.0, 0.0, 0.0]
    gyro_warmup_tau_s: float = Field(default=40.0, gt=0)
    gyro_random_walk_dps: float = 0.0
    #: The unit's sample rate is the nominal rate times ``1 + rate_error_ppm * 1e-6`` (its oscillator);
    #: it still reports the nominal rate.
    rate_error_ppm: float = 0.0
    #: How the unit sits in its slot, on top of the gimbal's ``mounting_deg`` (fixed-axis x, y, z degrees).
    mounting_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def gyro_bias_dps(self, t_s: npt.ArrayLike) -> FloatArray:
        """The gyro bias ``t_s`` seconds after the unit's start without its random walk (which is drawn
        sample by sample and is in no truth): ``bias + drift t + warmup (1 - exp(-t / tau))``, (n, 3)."""
        t = np.asarray(t_s, dtype=float).reshape(-1, 1)
        warm = 1.0 - np.exp(-t / self.gyro_warmup_tau_s)
        return np.asarray(self.gyro.b + t * np.asarray(self.gyro_drift_dps_per_s)
                          + warm * np.asarray(self.gyro_warmup_dps), dtype=float)


class Environment(Frozen):
    gravity_mps2: float = 9.81
    #: Magnitude of the local magnetic field in the units the magnetometer is calibrated to (1 by default).
    field_magnitude: float = 1.0
    #: Field inclination below the horizontal (UK: about 70 deg).
    inclination_deg: float = 70.0


class UnitSpread(Frozen):
    """How simulated units differ from nominal (defaults near MPU-9250 accel/gyro, HMC5883L mag)."""

    accel_counts_per_g: float = 16384.0  # +-2 g, 16 bit
    gyro_counts_per_dps: float = 65.5  # +-500 deg/s, 16 bit
    mag_counts_per_field: float = 534.0  # 0.49 G at 1090 LSB/G
    gain_spread: float = 0.03  # relative sd of each gain
    #: sd of the off-diagonal gain terms, relative to the nominal gain (symmetric: cross-axis sensitivity)
    cross_axis: float = 0.002
    accel_bias_sd_mps2: float = 0.25
    gyro_bias_sd_dps: float = 2.0
    mag_bias_sd: float = 0.3  # hard iron, field units
    accel_noise_mps2: float = 0.033  # 300 ug/sqrt(Hz) at 128 Hz bandwidth
    gyro_noise_dps: float = 0.11  # 0.01 deg/s/sqrt(Hz)
    mag_noise: float = 0.006  # ~3 mG
    gyro_drift_sd_dps_per_s: float = 0.005
    #: sd of the gyro bias warm-up amplitude and its time constant: over a 6 s rotation window its
    #: curvature moves the integral by well under 1e-5 of the angle.
    gyro_warmup_sd_dps: float = 0.2
    gyro_warmup_tau_s: float = 40.0
    gyro_random_walk_dps: float = 0.0005
    #: sd of the units' sample-rate error (crystal tolerance), ppm.
    rate_error_sd_ppm: float = 30.0


def random_unit(rng: np.random.Generator, spread: UnitSpread, env: Environment) -> UnitTruth:
    def gain(nominal: float) -> list[list[float]]:
        K = np.diag(nominal * (1 + spread.gain_spread * rng.standard_normal(3)))
        if spread.cross_axis:
            off = spread.cross_axis * nominal * rng.standard_normal((3, 3))
            K = K + (off + off.T) / 2 * (1 - np.eye(3))
        rows: list[list[float]] = K.tolist()
        return rows

    i16 = (-32768, 32767)
    return UnitTruth(
        accel=SensorTruth(gain=gain(env.gravity_mps2 / spread.accel_counts_per_g),
                          bias=(spread.accel_bias_sd_mps2 * rng.standard_normal(3)).tolist(),
                          noise_sd=spread.accel_noise_mps2, range=i16),
        gyro=SensorTruth(gain=gain(1.0 / spread.gyro_counts_per_dps),
                         bias=(spread.gyro_bias_sd_dps * rng.standard_normal(3)).tolist(),
                         noise_sd=spread.gyro_noise_dps, range=i16),
        mag=SensorTruth(gain=gain(env.field_magnitude / spread.mag_counts_per_field),
                        bias=(spread.mag_bias_sd * rng.standard_normal(3)).tolist(),
                        noise_sd=spread.mag_noise, range=(-2048, 2047)),
        gyro_drift_dps_per_s=(spread.gyro_drift_sd_dps_per_s * rng.standard_normal(3)).tolist(),
        gyro_warmup_dps=(spread.gyro_warmup_sd_dps * rng.standard_normal(3)).tolist(),
        gyro_warmup_tau_s=spread.gyro_warmup_tau_s,
        gyro_random_walk_dps=spread.gyro_random_walk_dps,
        rate_error_ppm=float(spread.rate_error_sd_ppm * rng.standard_normal()),
    )


def calibration_truth(truth: UnitTruth) -> dict[str, Any]:
    """The unit's true eq. 1 parameters as calibration.json states them: per sensor ``gain`` (3x3, output
    units per count) and ``bias`` (``b``, output units; the gyro's at the start of the run)."""
    return {kind: {"gain": s.gain, "bias": s.bias}
            for kind, s in (("accel", truth.accel), ("gyro", truth.gyro), ("mag", truth.mag))}
