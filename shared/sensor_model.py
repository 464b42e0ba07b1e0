"""The report's sensor model (eq. 1-4): calibrated ``c = K u - b``.

``u`` are raw counts, ``K`` the gain (diagonal in the report, eq. 4; symmetric 3x3 in the full model)
and ``b`` the bias in output units (eq. 3). The same offset in raw counts is ``B = K^-1 b``, so that
``c = K (u - B)``.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class SensorKind(StrEnum):
    ACCEL = "accel"
    MAG = "mag"
    GYRO = "gyro"


class GainModel(StrEnum):
    """``diagonal``: the report's decoupled axes (eq. 4); ``full``: a 3x3 gain with cross-axis terms."""

    DIAGONAL = "diagonal"
    FULL = "full"


#: Output units of each sensor after calibration, as the report's defaults give them.
OUTPUT_UNITS: dict[SensorKind, str] = {
    SensorKind.ACCEL: "m/s^2",
    SensorKind.MAG: "field units (1 = local field magnitude)",
    SensorKind.GYRO: "deg/s",
}

#: Field magnitude ``m`` of eq. 5-6 by default: 9.8 m/s^2 and 1, as the report uses.
DEFAULT_FIELD: dict[SensorKind, float] = {SensorKind.ACCEL: 9.8, SensorKind.MAG: 1.0}


def as_gain_matrix(gain: ArrayLike) -> FloatArray:
    """A 3-vector (diagonal gain) or a 3x3 matrix, as a 3x3 float matrix."""
    K = np.asarray(gain, dtype=float)
    if K.shape == (3,):
        return np.diag(K)
    if K.shape == (3, 3):
        return K
    raise ValueError(f"gain must have 3 or 3x3 entries, got shape {K.shape}")


def calibrate(raw: ArrayLike, gain: ArrayLike, bias: ArrayLike) -> FloatArray:
    """Eq. 1 on rows of raw samples: ``c_i = K u_i - b``."""
    u = np.asarray(raw, dtype=float)
    return np.asarray(u @ as_gain_matrix(gain).T - np.asarray(bias, dtype=float), dtype=float)


def bias_raw(gain: ArrayLike, bias: ArrayLike) -> FloatArray:
    """The bias as a raw-count offset ``B`` with ``c = K (u - B)``: ``B = K^-1 b``."""
    return np.asarray(np.linalg.solve(as_gain_matrix(gain), np.asarray(bias, dtype=float)), dtype=float)
