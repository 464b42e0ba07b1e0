"""Parameter standard deviations from the Jacobian at the optimum: ``cov = s^2 (J^T J)^-1``.

``s^2 = sum r_i^2 / (n - p)`` is the residual variance; with no spare degree of freedom the uncertainty
is unknown and reported as NaN rather than as a misleading zero. Batched over units, weighted by sample.
"""

from __future__ import annotations

import numpy as np

from shared.sensor_model import FloatArray, GainModel


def field_residuals(raw: FloatArray, K: FloatArray, b: FloatArray, field: FloatArray) -> FloatArray:
    """``r_i = m - |K u_i - b|`` (eq. 5) for ``raw`` (B, N, 3), ``K`` (B, 3, 3), ``b`` (B, 3)."""
    c = np.einsum("bij,bnj->bni", K, raw) - b[:, None, :]
    return np.asarray(field[:, None] - np.linalg.norm(c, axis=-1), dtype=float)


def field_jacobian(raw: FloatArray, K: FloatArray, b: FloatArray, model: GainModel) -> FloatArray:
    """``d r_i / d theta`` (B, N, p); theta = diagonal gains, then off-diagonal (full model), then b."""
    c = np.einsum("bij,bnj->bni", K, raw) - b[:, None, :]
    n = c / np.linalg.norm(c, axis=-1, keepdims=True)
    cols = [-n[..., a] * raw[..., a] for a in range(3)]
    if model is GainModel.FULL:
        for a, c2 in ((0, 1), (0, 2), (1, 2)):
            cols.append(-(n[..., a] * raw[..., c2] + n[..., c2] * raw[..., a]))
    cols.extend(n[..., a] for a in range(3))
    return np.stack(cols, axis=-1)


def parameter_std(J: FloatArray, residuals: FloatArray, weights: FloatArray) -> FloatArray:
    """Standard deviation of every parameter, (B, p); NaN where ``n <= p``."""
    p = J.shape[-1]
    n = weights.sum(axis=1)
    dof = n - p
    s2 = np.einsum("bn,bn->b", weights, residuals**2) / np.where(dof > 0, dof, 1)
    info = np.einsum("bnp,bn,bnq->bpq", J, weights, J)
    cov = s2[:, None, None] * np.linalg.pinv(info)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    std[dof <= 0] = np.nan
    return np.asarray(std, dtype=float)
