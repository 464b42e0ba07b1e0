"""What a set of static poses tells eq. 6's full fit, for choosing poses before a routine runs.

The accelerometer and magnetometer fits (eq. 6, the line's full model: six gains of a symmetric ``K``, three
biases) are unweighted least squares; at a nominal unit the residual of pose ``i`` has the Jacobian row ``J_i``
(``_uncertainty.field_jacobian``) and the noise ``sd^2 / N_i`` of its mean of ``N_i`` samples. The Fisher
information of a design is ``F = sum_i N_i / sd^2 J_i^T J_i`` (the inverse of the covariance when the dwells
are equal, close to it otherwise), here for parameters made relative (gains over the nominal gain, biases
over the field's magnitude), so the accelerometer's and the magnetometer's add up in one criterion. A design
is D-optimal when ``log det F`` is largest; adding pose ``c`` to a design raises it by
``log(1 + N_c / sd^2 j_c^T F^-1 j_c)`` (the matrix determinant lemma), which ranks every candidate at once.

A design the full model can fit also needs every cross-axis term excited (``field.cross_axis_inflation``),
each sensor axis turned through the field (``design.SPAN_MIN``) and more poses than parameters, by enough
residual degrees of freedom that the record's misfit test and its Student widening mean something.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.calibration._uncertainty import field_jacobian
from services.calibration.design import SPAN_MIN
from services.calibration.field import MAX_CROSS_AXIS_INFLATION, cross_axis_inflation
from shared.sensor_model import FloatArray, GainModel

#: Parameters of the full model (six gains of a symmetric K, three biases).
FULL_PARAMETERS = 9
#: Regularisation of a design with fewer poses than parameters, relative to one pose's information: it lets the
#: first poses be ranked (a singular F has no determinant) without favouring any direction.
_RIDGE = 1e-6


@dataclass(frozen=True)
class FieldSensor:
    """One sensor of eq. 6 at its nominal: the field's world direction and magnitude, the diagonal gains and
    biases (output units), the white noise per sample (output units)."""

    world: FloatArray
    magnitude: float
    gain: FloatArray
    bias: FloatArray
    noise_sd: float

    def jacobian(self, R_world_sensor: FloatArray) -> FloatArray:
        """The relative parameters' Jacobian rows (N, 9) at orientations ``R_world_sensor`` (N, 3, 3)."""
        d = np.einsum("nji,j->ni", np.asarray(R_world_sensor, dtype=float), self.world / np.linalg.norm(self.world))
        raw = (self.magnitude * d + self.bias) / self.gain
        K = np.diag(self.gain)
        J = field_jacobian(raw[None], K[None], self.bias[None], GainModel.FULL)[0]
        scale = np.r_[self.gain, np.sqrt(self.gain[[0, 0, 1]] * self.gain[[1, 2, 2]]), np.full(3, self.magnitude)]
        return np.asarray(J * scale / self.noise_sd, dtype=float)  # whitened: one sd of a sample's noise

    def directions(self, R_world_sensor: FloatArray) -> FloatArray:
        return np.asarray(np.einsum("nji,j->ni", np.asarray(R_world_sensor, dtype=float),
                                    self.world / np.linalg.norm(self.world)), dtype=float)


@dataclass(frozen=True)
class Shortfall:
    """What keeps a set of poses from being a design the full model fits well: one sentence each (empty:
    none)."""

    reasons: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.reasons


class PoseInformation:
    """The information of a growing set of static poses for the accelerometer and the magnetometer (module
    doc); candidates are orientations (C, 3, 3), each with the samples its mean would average."""

    def __init__(self, sensors: dict[str, FieldSensor], candidates: FloatArray, candidate_samples: FloatArray,
                 min_dof: int, inflation_max: float = MAX_CROSS_AXIS_INFLATION / 4) -> None:
        self.sensors = sensors
        self.R = np.asarray(candidates, dtype=float)
        self.samples = np.asarray(candidate_samples, dtype=float)
        self.min_dof = min_dof
        self.inflation_max = inflation_max
        self._J = {name: s.jacobian(self.R) for name, s in sensors.items()}
        self._dirs = {name: s.directions(self.R) for name, s in sensors.items()}

    def information(self, chosen: list[int], samples: list[float]) -> dict[str, FloatArray]:
        """Each sensor's F (9, 9) for candidates ``chosen`` with ``samples`` each."""
        w = np.asarray(samples, dtype=float)
        return {name: np.asarray((J[chosen] * w[:, None]).T @ J[chosen], dtype=float)
                for name, J in self._J.items()}

    def _ridged(self, F: FloatArray) -> FloatArray:
        return F + _RIDGE * float(np.max(self.samples)) * np.eye(F.shape[0])

    def log_det(self, chosen: list[int], samples: list[float]) -> float:
        """The D-criterion: the sum over sensors of ``log det F`` (regularised, see ``_RIDGE``)."""
        return float(sum(np.linalg.slogdet(self._ridged(F))[1] for F in self.information(chosen, samples).values()))

    def gains(self, chosen: list[int], samples: list[float], added_samples: float | None = None) -> FloatArray:
        """Per candidate (C,) the rise of the D-criterion if it were added with its own samples (or
        ``added_samples``)."""
        n = self.samples if added_samples is None else added_samples
        out = np.zeros(len(self.R))
        for name, F in self.information(chosen, samples).items():
            inv = np.linalg.inv(self._ridged(F))
            J = self._J[name]
            out += np.log1p(n * np.einsum("ci,ij,cj->c", J, inv, J))
        return out

    def shortfall(self, chosen: list[int]) -> Shortfall:
        """Why poses ``chosen`` are not yet a design the full model fits well (``Shortfall``)."""
        reasons: list[str] = []
        need = FULL_PARAMETERS + self.min_dof
        if len(chosen) < need:
            reasons.append(f"{len(chosen)} static poses: the full model's {FULL_PARAMETERS} parameters and "
                           f"{self.min_dof} residual degrees of freedom need {need}")
        for name in self.sensors:
            if not chosen:
                break
            inflation = cross_axis_inflation(self._J[name][chosen])
            if float(np.max(inflation)) > self.inflation_max:
                reasons.append(f"{name}: a parameter's variance is {float(np.max(inflation)):.0f}x that of a balanced "
                               f"design (at most {self.inflation_max:g})")
            d = self._dirs[name][chosen]
            span = d.max(axis=0) - d.min(axis=0)
            for a in range(3):
                if span[a] < SPAN_MIN:
                    reasons.append(f"{name} {'xyz'[a]}: the field spans {span[a]:.2f} of it (at least {SPAN_MIN:g})")
                if name == "accel" and (d[:, a].max() < 0.5 or d[:, a].min() > -0.5):
                    reasons.append(f"accel {'xyz'[a]}: not turned towards and away from gravity")
        return Shortfall(tuple(reasons))
