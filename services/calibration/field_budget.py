"""The uncertainty budget of an accelerometer or magnetometer fit (eq. 6), term by term.

At the optimum the residuals ``r_i = m - |K u_i - b|`` have the Jacobian ``J`` (``_uncertainty``); the fit
is unweighted least squares, so a perturbation ``dr`` of the residuals moves the parameters by
``dtheta = -(J^T J)^-1 J^T dr`` and independent residual noise of variance ``s_i^2`` gives the sandwich
``(J^T J)^-1 J^T diag(s_i^2) J (J^T J)^-1``. The terms:

- ``noise``: each pose mean's white noise. Measured, where the station sent every pose's sample spread
  and count: raw sd ``sd_ia / sqrt(N_i)`` per axis, seen along the calibrated field's direction ``n_i``,
  ``s_i^2 = sum_a ((K^T n_i)_a sd_ia)^2 / N_i``. Without them (a file of means) the residuals' own
  variance stands for noise and misfit together, widened to Student's t for its few degrees of freedom.
- ``quantisation``: a mean of samples whose noise is below half a count is not dithered: the ADC step
  stays in it, ``1/sqrt(12)`` count per axis and pose (shared by the poses that repeat one orientation;
  zero where the noise dithers it).
- ``misfit``: residuals beyond the noise (a model that leaves cross-axis terms out, a field disturbed at
  some poses): when their chi-square exceeds its 95 % point, the excess variance over the noise, spread
  like white noise (``(J^T J)^-1`` times it).
- ``field``: eq. 6 scales ``K`` and ``b`` with ``m``, so a relative uncertainty ``u(m)/m`` moves every
  parameter in proportion, all together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.calibration._theta import gains_of
from services.calibration.budget import Term, chi2_upper, student_inflation
from shared.sensor_model import FloatArray, GainModel


def _dK_db(dtheta: FloatArray, model: GainModel) -> tuple[FloatArray, FloatArray]:
    """A parameter perturbation (``_theta``'s order) as ``dK``, ``db``."""
    return gains_of(dtheta[None], model)[0], dtheta[-3:]


def _term_of_covariance(name: str, detail: str, cov: FloatArray, model: GainModel) -> Term:
    """A term from a parameter covariance: each parameter's standard deviation (its eigenvectors would be
    the independent perturbations; their squares sum to the diagonal)."""
    if not np.all(np.isfinite(cov)):
        return Term.unknown(name, detail)
    gain_sd, bias_sd = _dK_db(np.sqrt(np.clip(np.diag(cov), 0.0, None)), model)
    return Term(name, detail, np.abs(gain_sd), np.abs(bias_sd))


def _rounding(J: FloatArray, along: FloatArray, raw: FloatArray, quiet: np.ndarray) -> FloatArray:
    """``J^T cov(dr) J`` of the ADC step kept in the means of quiet axes: a pose visited again (the grid's
    poses along one axis, whatever the roll) rounds the same way, so its rounding is shared, not averaged."""
    out = np.zeros((J.shape[1], J.shape[1]))
    if not np.any(quiet):  # the usual case: noise dithers every axis
        return out
    groups: dict[tuple[float, ...], list[int]] = {}
    for i, row in enumerate(np.round(raw)):
        groups.setdefault(tuple(row.tolist()), []).append(i)
    for members in groups.values():
        for a in range(3):
            v = sum((J[i] * along[i, a] for i in members if quiet[i, a]), np.zeros(J.shape[1]))
            out += np.outer(v, v) / 12.0
    return out


@dataclass(frozen=True)
class FieldBudget:
    terms: list[Term]
    #: Covariance of the parameters (theta order) from the terms that are random between poses (noise,
    #: quantisation, misfit): what moves the calibrated direction of a vector, for the gyro's measured turn.
    direction_cov: FloatArray
    #: Chi-square of the residuals against the measured noise and its degrees of freedom (None: no noise
    #: measured).
    chi2: float | None
    dof: int


def field_budget(J: FloatArray, resid: FloatArray, raw: FloatArray, K: FloatArray, b: FloatArray,
                 model: GainModel, m: float, field_sd: float, field_source: str,
                 pose_sd: FloatArray | None, pose_n: FloatArray | None,
                 info_inv: FloatArray | None = None) -> FieldBudget:
    """The budget of one unit: ``J`` (N, p), residuals (N,), raw means (N, 3) at the optimum ``K``, ``b``;
    ``info_inv`` is ``(J^T J)^+`` where the caller has it already (a batch's, computed at once)."""
    n, p = J.shape
    dof = n - p
    info: FloatArray = np.asarray(np.linalg.pinv(J.T @ J) if info_inv is None else info_inv, dtype=float)
    terms: list[Term] = []
    chi2: float | None = None
    if pose_sd is not None and pose_n is not None:
        c = raw @ K.T - b
        along = (c / np.linalg.norm(c, axis=1, keepdims=True)) @ K  # (K^T n_i) per pose, rows
        sd = np.asarray(pose_sd, dtype=float)
        counts = np.asarray(pose_n, dtype=float)[:, None]
        noise_var = np.sum((along * sd) ** 2 / counts, axis=1)
        quiet = sd < 0.5
        q_var = np.sum(along**2 * np.where(quiet, 1.0 / 12.0, 0.0), axis=1)
        sandwich = info @ (J.T * noise_var) @ J @ info
        terms.append(_term_of_covariance(
            "noise", f"white noise of the {n} pose means, measured on their samples (raw sd / sqrt(count))",
            sandwich, model))
        q_cov = info @ _rounding(J, along, raw, quiet) @ info
        terms.append(_term_of_covariance(
            "quantisation", "the ADC step where the noise is under half a count (1/sqrt(12) count); zero where "
            "the noise dithers it", q_cov, model))
        expected = noise_var + q_var
        chi2 = float(np.sum(resid**2 / np.where(expected > 0, expected, np.inf))) if np.all(expected > 0) \
            else float("inf")
        cov_random = sandwich + q_cov
        if dof > 0 and chi2 > chi2_upper(dof):
            excess = max(float(resid @ resid) / dof - float(np.mean(expected)), 0.0) * student_inflation(dof) ** 2
            misfit_cov = excess * info
            terms.append(_term_of_covariance(
                "misfit", f"residuals beyond the noise (chi-square {chi2:.1f} on {dof} degrees of freedom, over its "
                f"95 % point {chi2_upper(dof):.1f}): the model or the poses do not describe every mean",
                misfit_cov, model))
            cov_random = cov_random + misfit_cov
        else:
            terms.append(Term.zero("misfit", f"none shown: chi-square {chi2:.1f} on {dof} degrees of freedom, "
                                             "within the noise"))
    else:
        inflation = student_inflation(dof)
        s2 = float(resid @ resid) / dof if dof > 0 else float("nan")
        cov_random = s2 * inflation**2 * info
        terms.append(_term_of_covariance(
            "noise", f"noise and misfit together, from the residuals ({dof} degrees of freedom, widened to "
            "Student's t): the file holds no per-pose noise", cov_random, model))
    rel = field_sd / m
    terms.append(Term.from_perturbations(
        "field", f"eq. 6's m = {m:.6g} known to {field_sd:.2g} ({rel:.2g} relative): {field_source}",
        [K * rel], [b * rel]))
    return FieldBudget(terms, cov_random, chi2, dof)
