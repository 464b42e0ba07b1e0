"""The accelerometer's and magnetometer's fit parameters as one vector ``theta`` (eq. 6): the diagonal gains,
then the full model's three off-diagonal gains (``K`` is symmetric), then the bias ``b``, batched over units."""

from __future__ import annotations

import numpy as np

from shared.sensor_model import FloatArray, GainModel

OFF_DIAGONAL = ((0, 1), (0, 2), (1, 2))


def gains_of(theta: FloatArray, model: GainModel) -> FloatArray:
    """(B, p) parameters -> (B, 3, 3) gain matrices."""
    K = np.zeros((theta.shape[0], 3, 3))
    K[:, [0, 1, 2], [0, 1, 2]] = theta[:, :3]
    if model is GainModel.FULL:
        for col, (i, j) in enumerate(OFF_DIAGONAL, start=3):
            K[:, i, j] = K[:, j, i] = theta[:, col]
    return K


def theta_of(K: FloatArray, b: FloatArray, model: GainModel) -> FloatArray:
    """(B, 3, 3) gains and (B, 3) biases -> (B, p) parameters."""
    parts = [K[:, [0, 1, 2], [0, 1, 2]]]
    if model is GainModel.FULL:
        parts.append(np.stack([K[:, i, j] for i, j in OFF_DIAGONAL], axis=1))
    parts.append(b)
    return np.concatenate(parts, axis=1)
