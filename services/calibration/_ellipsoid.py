"""Closed-form initial guess for eq. 6: a linear least-squares ellipsoid through the raw samples.

Raw samples of a sensor in a homogeneous field lie on the ellipsoid ``|K u - b| = m``. Written as the
quadric ``v^T A v + d^T v = 1`` (``v`` the centred, scaled samples) it is linear in ``A`` and ``d``;
``K = m sqrtm(A / g)`` and ``b = K c0`` follow, with centre ``c0 = -A^-1 d / 2`` and
``g = 1 + c0^T A c0``. Started from here Ipopt needs one or two Newton steps, and it never meets the
trap ``K = 0, |b| = m`` that zeroes every residual of eq. 6.

Everything is batched over units (leading axis) with per-sample weights, so padded rows weigh nothing.
"""

from __future__ import annotations

import numpy as np

from shared.sensor_model import FloatArray, GainModel


def ellipsoid_guess(
    raw: FloatArray, weights: FloatArray, field: FloatArray, model: GainModel
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """``raw`` (B, N, 3), ``weights`` (B, N), ``field`` (B,) -> ``K`` (B, 3, 3), ``b`` (B, 3), ``ok`` (B,).

    ``ok`` is False where the samples do not lie on an ellipsoid (the quadric is not positive definite).
    """
    wsum = weights.sum(axis=1)
    mu = np.einsum("bn,bnk->bk", weights, raw) / wsum[:, None]
    scale = np.max(np.abs(raw - mu[:, None, :]) * (weights[:, :, None] > 0), axis=(1, 2))
    scale = np.where(scale > 0, scale, 1.0)
    v = (raw - mu[:, None, :]) / scale[:, None, None]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    if model is GainModel.DIAGONAL:
        design = np.stack([x * x, y * y, z * z, x, y, z], axis=-1)
    else:
        design = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, x, y, z], axis=-1)
    dw = design * weights[:, :, None]
    normal = np.einsum("bnq,bnr->bqr", dw, design)
    rhs = dw.sum(axis=1)
    q = design.shape[-1]
    # A tiny ridge keeps a degenerate unit from breaking the whole batch; such units are refused anyway.
    normal = normal + 1e-12 * np.trace(normal, axis1=1, axis2=2)[:, None, None] * np.eye(q)
    coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    B = raw.shape[0]
    A = np.zeros((B, 3, 3))
    A[:, [0, 1, 2], [0, 1, 2]] = coef[:, :3]
    if model is GainModel.FULL:
        for col, (i, j) in zip(range(3, 6), ((0, 1), (0, 2), (1, 2)), strict=True):
            A[:, i, j] = A[:, j, i] = coef[:, col]
    d = coef[:, -3:]
    c0 = -0.5 * np.linalg.solve(A, d[..., None])[..., 0]
    g = 1.0 + np.einsum("bi,bij,bj->b", c0, A, c0)
    M = A / g[:, None, None]
    eigval, eigvec = np.linalg.eigh(M)
    ok = np.all(eigval > 0, axis=1) & np.all(np.isfinite(eigval), axis=1)
    root = np.sqrt(np.clip(eigval, 1e-300, None))
    K_v = field[:, None, None] * np.einsum("bik,bk,bjk->bij", eigvec, root, eigvec)
    K = K_v / scale[:, None, None]
    b = np.einsum("bij,bj->bi", K_v, c0) + np.einsum("bij,bj->bi", K, mu)
    if model is GainModel.DIAGONAL:
        K = K * np.eye(3)
    return K, b, ok
