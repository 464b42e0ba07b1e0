"""Uncertainty budgets (the GUM's way): each source of uncertainty as its own term, then combined.

A term is a set of independent first-order perturbations of the parameters, each one standard
uncertainty of one input (a sample mean's noise, the rotation angle, the sample period, ...) pushed
through the fit: ``dK`` (3x3) and ``db`` (3). Within a term the perturbations are independent, so the
term's variance is the sum of their squares; terms are independent of one another, so the combined
variance is the sum over terms. Correlations inside one perturbation (a period error scales every gain
of a row together, say) are kept, because the perturbation moves all parameters at once.

The record states each term in the parameters' own shape (``BudgetTerm``): its standard uncertainty of
every gain (3, or 3x3 for the full model) and bias.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.records import BudgetTerm
from shared.sensor_model import FloatArray, GainModel


@dataclass(frozen=True)
class Term:
    """One source: its name, a sentence on where its size comes from, and the standard deviations of every
    gain (3x3) and bias (3) it causes. NaN: the term could not be estimated (it then leaves the combined
    uncertainty unknown too)."""

    name: str
    detail: str
    gain_sd: FloatArray  # (3, 3)
    bias_sd: FloatArray  # (3,)

    @staticmethod
    def from_perturbations(name: str, detail: str, dK: Sequence[FloatArray] | FloatArray,
                           db: Sequence[FloatArray] | FloatArray) -> Term:
        """The term of independent perturbations ``dK[i]``, ``db[i]`` (each one standard uncertainty; a
        sequence, or a stack (P, 3, 3) and (P, 3))."""
        k = np.asarray(dK, dtype=float).reshape(-1, 3, 3)
        b = np.asarray(db, dtype=float).reshape(-1, 3)
        if len(k) != len(b):
            raise ValueError(f"{len(k)} gain perturbations and {len(b)} bias perturbations; expected one of each")
        return Term(name, detail, np.sqrt(np.sum(k**2, axis=0)), np.sqrt(np.sum(b**2, axis=0)))

    @staticmethod
    def zero(name: str, detail: str) -> Term:
        return Term(name, detail, np.zeros((3, 3)), np.zeros(3))

    @staticmethod
    def unknown(name: str, detail: str) -> Term:
        return Term(name, detail, np.full((3, 3), np.nan), np.full(3, np.nan))


def combined(terms: Sequence[Term]) -> tuple[FloatArray, FloatArray]:
    """Root sum of squares of every term: the combined standard uncertainty of ``K`` (3x3) and ``b`` (3)."""
    var_K = np.zeros((3, 3))
    var_b = np.zeros(3)
    for t in terms:
        var_K = var_K + t.gain_sd**2
        var_b = var_b + t.bias_sd**2
    return np.sqrt(var_K), np.sqrt(var_b)


def _gain_shape(sd: FloatArray, model: GainModel) -> list[float | None] | list[list[float | None]]:
    if model is GainModel.DIAGONAL:
        diag: list[float | None] = [float(v) for v in np.diag(sd)]
        return diag
    rows: list[list[float | None]] = [[float(v) for v in row] for row in sd]
    return rows


def record_terms(terms: Sequence[Term], model: GainModel) -> list[BudgetTerm]:
    """The budget as the record states it (the gains in the model's shape)."""
    return [BudgetTerm(name=t.name, detail=t.detail, gain=_gain_shape(t.gain_sd, model),
                       bias=[float(v) for v in t.bias_sd]) for t in terms]


def record_std(terms: Sequence[Term], model: GainModel) -> tuple[list[float | None] | list[list[float | None]],
                                                                  list[float | None]]:
    """``gain_std`` and ``bias_std`` of the record: the combined uncertainty in the model's shape."""
    K, b = combined(terms)
    return _gain_shape(K, model), [float(v) for v in b]


def student_inflation(dof: int) -> float:
    """The standard deviation of Student's t with ``dof`` degrees of freedom, relative to the normal's:
    a Type A uncertainty estimated from ``dof`` residuals is that much less certain than its value says.
    NaN where the t distribution has no variance (``dof <= 2``)."""
    return float(np.sqrt(dof / (dof - 2))) if dof > 2 else float("nan")


def chi2_upper(dof: int, z: float = 1.645) -> float:
    """The chi-square quantile at the normal quantile ``z`` (1.645: 95 %), by Wilson and Hilferty's cube-root
    approximation (good to a few per cent from 3 degrees of freedom)."""
    a = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - a + z * np.sqrt(a)) ** 3)
