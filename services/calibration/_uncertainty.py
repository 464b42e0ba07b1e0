"""Eq. 5's residuals and their Jacobian at the optimum, batched over units: what the uncertainty budget
(``field_budget.py``) and the routine's prediction (``design.py``) push the noise through."""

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
