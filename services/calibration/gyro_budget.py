"""The uncertainty budget of a gyroscope fit (eq. 7-8), term by term (``budget.py``).

Write eq. 7 for every rotation ``a`` as ``K S_a = r_a n_a``: ``S_a = T sum_t (u_t - ubar_t)`` the bias-free
integral (raw counts * s), ``r_a`` the angle turned and ``n_a`` the axis it turned about (the sensor axis
``e_a`` for the diagonal model, whose gain is ``k_a = r_a / S_aa``). With ``S = [S_a]`` and ``D = [r_a n_a]``,
``K = D S^-1`` and every input's perturbation moves the gain by ``dK = (dD - K dS) S^-1``; the bias of eq. 1
is ``b = K ubar`` (``ubar`` the raw mean of every still window), so ``db = dK ubar + K dubar``. The terms:

- ``noise``: white noise of the rotation samples and of the two still means of eq. 8 in every ``S`` entry
  (``gyro.integral_sd``), and of the bias's still means;
- ``angle``: ``r_a`` as measured (``turn.py``) or, where no field could measure it, as commanded with the
  rig's stated accuracy;
- ``axis``: the direction ``n_a`` (full model), measured or taken from the rig's accuracy likewise;
- ``period``: eq. 7's ``T`` (one clock for every rotation: ``S`` and ``K`` scale together);
- ``drift``: eq. 8 draws the bias as a straight line between the still windows' means; a bias that curves
  (a warm-up) of second derivative ``gamma`` leaves ``gamma`` times ``chord_gap`` in the integral of a
  rotation (the parabola's integral over the rotation less the line's), ``gamma`` from a parabola through
  the bias's still means over the run;
- ``quantisation``: where the rate noise is under half a count the ADC step is not dithered: ``1/sqrt(12)``
  count per sample in ``S`` and in each still mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.calibration.budget import Term
from shared.sensor_model import FloatArray, GainModel


@dataclass(frozen=True)
class RotationInputs:
    """What one rotation contributes, all in raw counts, seconds and degrees."""

    axis: int
    S: FloatArray  # (3,) bias-free integral
    S_noise_sd: FloatArray  # (3,)
    r_deg: float
    r_sd_deg: float
    r_source: str
    n: FloatArray  # (3,) unit axis
    n_cov: FloatArray  # (3, 3) its direction's covariance, rad^2
    duration_s: float
    still_s: tuple[float, float]  # the still windows' lengths before and after
    quantised: np.ndarray  # (3,) bool: noise below half a count, per gyro axis
    rows: int
    period_s: float


def _directions(covs: FloatArray) -> list[list[FloatArray]]:
    """Independent one-sd tilts of each axis from its direction's covariance (R, 3, 3): its eigenvectors,
    scaled."""
    lam, V = np.linalg.eigh((covs + np.swapaxes(covs, 1, 2)) / 2)
    return [[V[r, :, k] * np.sqrt(lam[r, k]) for k in range(3) if lam[r, k] > 0] for r in range(len(covs))]


def gyro_budget(K: FloatArray, rotations: list[RotationInputs], ubar: FloatArray, ubar_sem: FloatArray,
                period_rel_sd: float, curvature: FloatArray | None, model: GainModel) -> list[Term]:
    """The terms for one unit: ``K`` (3x3; diagonal for that model) fitted from ``rotations``; ``ubar`` the raw
    bias and ``ubar_sem`` its noise; ``curvature`` the bias's second derivative per axis (raw counts/s^2),
    None if unknown."""
    full = model is GainModel.FULL
    mine = sorted(rotations, key=lambda r: r.axis)
    by_axis = {r.axis: r for r in mine}
    if full:
        S_inv = np.linalg.inv(np.column_stack([r.S for r in mine]))

    def perturbed(cols: list[tuple[int, FloatArray]], of_D: bool) -> FloatArray:
        """``dK`` (P, 3, 3) of perturbations each of one column: ``(a, v)`` sets the column ``a`` (the rotation
        about axis ``a``) of ``dD`` (``of_D``) or of ``dS`` to ``v``, the other held."""
        if full:  # dK = (dD - K dS) S^-1, every perturbation at once
            d = np.zeros((len(cols), 3, 3))
            for k, (a, v) in enumerate(cols):
                d[k, :, a] = v
            return np.asarray((d if of_D else -(K @ d)) @ S_inv, dtype=float)
        dK = np.zeros((len(cols), 3, 3))
        for k, (a, v) in enumerate(cols):  # diagonal: k_a = r_a / S_aa moves with its own entries alone
            r, x = by_axis[a], v[a]
            if x:
                dK[k, a, a] = K[a, a] * (x / r.r_deg if of_D else -(x / r.S[a]))
        return dK

    def term(name: str, detail: str, cols: list[tuple[int, FloatArray]], of_D: bool,
             extra_db: FloatArray | None = None) -> Term:
        """The term of the perturbations ``cols`` (``perturbed``) and of ``extra_db``: the bias's alone."""
        dK = perturbed(cols, of_D)
        db = dK @ ubar
        if extra_db is not None:
            dK = np.concatenate([dK, np.zeros((len(extra_db), 3, 3))])
            db = np.concatenate([db, extra_db])
        return Term.from_perturbations(name, detail, dK, db)

    eye = np.eye(3)
    noise = [(r.axis, eye[k] * r.S_noise_sd[k]) for r in mine for k in range(3) if full or k == r.axis]
    terms = [term("noise", "white rate noise of the rotation samples and of eq. 8's still means, and of the "
                           "bias's still means", noise, False, (K * ubar_sem).T)]
    angle = [(r.axis, r.n * r.r_sd_deg) for r in mine]
    sources = "; ".join(f"{'xyz'[r.axis]} {r.r_deg:.3f} deg +- {r.r_sd_deg:.3f} ({r.r_source})" for r in mine)
    terms.append(term("angle", f"the angle each rotation turned: {sources}", angle, True))
    if full:
        tilts = _directions(np.stack([r.n_cov for r in mine]))
        axis = [(r.axis, d * r.r_deg) for r, ds in zip(mine, tilts, strict=True) for d in ds]
        terms.append(term("axis", "the direction each rotation turned about: " + "; ".join(
            f"{'xyz'[r.axis]} +- {np.degrees(np.sqrt(max(np.trace(r.n_cov), 0) / 2)):.3f} deg" for r in mine),
            axis, True))
    dK_T = -K * period_rel_sd
    terms.append(Term.from_perturbations("period", f"eq. 7's sample period, {period_rel_sd:.2g} relative",
                                         [dK_T], [dK_T @ ubar]))
    if curvature is None:
        terms.append(Term.zero("drift", "not estimated: too few still means over the run to see the bias curve"))
    else:
        drift = [(r.axis, eye[k] * abs(curvature[k]) * chord_gap(r)) for r in mine for k in range(3)
                 if full or k == r.axis]
        terms.append(term("drift", "the bias's curvature over each rotation, which eq. 8's straight line between "
                                   "the still windows' middles leaves in the integral", drift, False))
    q = [(r.axis, eye[k] * r.period_s * np.sqrt(r.rows / 12 + 2 * (r.rows / 2) ** 2 / 12))
         for r in mine for k in range(3) if r.quantised[k] and (full or k == r.axis)]
    terms.append(term("quantisation", "the ADC step where the rate noise is under half a count (zero where the "
                                      "noise dithers it)", q, False))
    return terms


def chord_gap(r: RotationInputs) -> float:
    """What a unit curvature of the bias (``q = s^2 / 2``, ``s`` from the start of the window before) leaves
    in a rotation's integral (s^3): ``int q`` over the rotation less eq. 8's interpolation between the two
    windows' means, which stands at ``L/2`` times their sum over the rotation's samples."""
    w0, w1 = r.still_s
    L = r.duration_s
    inner = ((w0 + L) ** 3 - w0**3) / 6
    before = w0**2 / 6
    after = ((w0 + L + w1) ** 3 - (w0 + L) ** 3) / (6 * w1) if w1 > 0 else (w0 + L) ** 2 / 2
    return abs(inner - L / 2 * (before + after))


def bias_curvature(times_s: FloatArray, means: FloatArray, sems: FloatArray) -> FloatArray | None:
    """The bias's second derivative per axis (raw counts/s^2) from a parabola through the still means over
    the run, widened by its own standard error; None with fewer than 4 means."""
    t = np.asarray(times_s, dtype=float)
    if len(t) < 4 or np.ptp(t) <= 0:
        return None
    x = (t - t.mean()) / np.ptp(t)
    A = np.column_stack([np.ones_like(x), x, x**2])
    coef, *_ = np.linalg.lstsq(A, np.asarray(means, dtype=float), rcond=None)
    cov = np.linalg.pinv(A.T @ A)
    resid = np.asarray(means, dtype=float) - A @ coef
    dof = max(len(t) - 3, 1)
    s2 = np.maximum(np.sum(resid**2, axis=0) / dof, np.mean(np.asarray(sems, dtype=float) ** 2, axis=0))
    gamma = 2 * coef[2] / np.ptp(t) ** 2
    gamma_sd = 2 * np.sqrt(cov[2, 2] * s2) / np.ptp(t) ** 2
    return np.asarray(np.hypot(gamma, gamma_sd), dtype=float)
