"""Accelerometer and magnetometer calibration (eq. 5-6) for batches of units.

``min over K, b of sum_i (m - |K u_i - b|)^2`` over the static poses ``u_i`` of each unit, with ``K``
diagonal (eq. 4) or symmetric 3x3 (the full model: cross-axis and soft-iron terms; a general 3x3 gain is
not identifiable from magnitudes alone because a rotation of ``K`` leaves every ``|K u - b|`` unchanged).

Each unit is solved in normalised variables so Ipopt sees numbers of order one whatever the ADC scale:
with the closed-form guess ``(K0, b0)``, centre ``u0 = K0^-1 b0`` and radius ``s`` of the raw samples,
``v_i = (u_i - u0) / s``, ``K = (m / s) Kt`` and ``b = m bt + K u0``, so that eq. 6 becomes
``m^2 sum_i (1 - |Kt v_i - bt|)^2``: the same minimiser. Units of one batch are padded to a common pose
count with zero-weight rows and handled as arrays, so the per-unit cost is mostly the solver's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from services.calibration._checks import check_pose_count, check_samples, excitation, unexcited
from services.calibration._ellipsoid import ellipsoid_guess
from services.calibration._stacked import StackedSolver
from services.calibration._theta import OFF_DIAGONAL, gains_of, theta_of
from services.calibration._uncertainty import field_jacobian, field_residuals
from services.calibration.budget import record_std, record_terms
from services.calibration.field_budget import field_budget
from shared.errors import FitRefusedError
from shared.limits import Limits, rate
from shared.records import FitFailure, FitQuality, SensorCalibration, Verdict
from shared.sensor_model import (
    DEFAULT_FIELD,
    OUTPUT_UNITS,
    FloatArray,
    GainModel,
    SensorKind,
    bias_raw,
)

N_PARAMS = {GainModel.DIAGONAL: 6, GainModel.FULL: 9}
#: Largest factor by which a fitted gain may differ from the closed-form guess before it is degenerate.
MAX_GAIN_MOVE = 5.0


def check_pose_noise(job: FieldJob, what: str) -> None:
    """Per-pose noise, where given, matches the poses: a spread and a count for every one."""
    if not (np.isfinite(job.field_sd) and job.field_sd >= 0):
        raise FitRefusedError(f"{what}: field magnitude uncertainty {job.field_sd}; expected a finite sd >= 0")
    if (job.pose_sd is None) != (job.pose_n is None):
        raise FitRefusedError(f"{what}: per-pose noise needs both the samples' sd and their count; got one")
    if job.pose_sd is None or job.pose_n is None:
        return
    sd, n = np.asarray(job.pose_sd, dtype=float), np.asarray(job.pose_n, dtype=float)
    if sd.shape != np.shape(job.raw) or n.shape != (len(job.raw),) or not (np.all(np.isfinite(sd)) and
                                                                          np.all(sd >= 0) and np.all(n >= 1)):
        raise FitRefusedError(f"{what}: per-pose noise of shape {sd.shape} and counts {n.shape}; expected a finite "
                              f"sd >= 0 per axis and a count >= 1 for each of the {len(job.raw)} poses")


def pose_bucket(n: int) -> int:
    """Poses are padded (with zero weight) to a multiple of 16 so few solver shapes exist."""
    return max(16, -(-n // 16) * 16)


@dataclass(frozen=True)
class FieldJob:
    """One unit's static dataset: rows of raw ``(x, y, z)`` counts, one row per pose."""

    sensor: SensorKind
    raw: FloatArray
    field: float | None = None
    model: GainModel = GainModel.DIAGONAL
    #: ADC rails ``(low, high)``; a value at or beyond a rail is saturated.
    raw_range: tuple[float, float] | None = None
    #: Optional initial guess ``(K, b)`` (report section 5); by default the closed-form ellipsoid fit.
    initial: tuple[FloatArray, FloatArray] | None = None
    #: Per pose, the raw samples' standard deviation per axis (N, 3) and how many were averaged (N,): the
    #: noise of every mean, measured. Without them the noise is estimated from the residuals.
    pose_sd: FloatArray | None = None
    pose_n: FloatArray | None = None
    #: Standard uncertainty of ``m`` (output units) and where it comes from (the site's gravity model, a
    #: survey, the magnetometer's normalisation).
    field_sd: float = 0.0
    field_source: str = "the field magnitude given, taken as exact"

    @property
    def m(self) -> float:
        return self.field if self.field is not None else DEFAULT_FIELD[self.sensor]


def gain_matrix(theta: ca.SX, model: GainModel) -> ca.SX:
    t = theta
    if model is GainModel.DIAGONAL:
        return ca.diag(t[0:3])
    return ca.vertcat(
        ca.horzcat(t[0], t[3], t[4]), ca.horzcat(t[3], t[1], t[5]), ca.horzcat(t[4], t[5], t[2])
    )


def field_objective(model: GainModel, n_poses: int) -> ca.Function:
    """Eq. 6 for one unit in normalised variables; parameters are the scaled poses and their weights."""
    n_theta = N_PARAMS[model]
    theta = ca.SX.sym("theta", n_theta)
    p = ca.SX.sym("p", 4 * n_poses)
    V = ca.reshape(p[: 3 * n_poses], n_poses, 3)
    w = p[3 * n_poses:]
    b = theta[n_theta - 3:]
    C = V @ gain_matrix(theta, model).T - ca.repmat(b.T, n_poses, 1)
    r = 1 - ca.sqrt(ca.sum2(C**2))
    return ca.Function("eq6", [theta, p], [ca.sum1(w * r**2)])


def normalise(
    raw: FloatArray, w: FloatArray, m: FloatArray, K0: FloatArray, b0: FloatArray, model: GainModel
) -> tuple[FloatArray, FloatArray, tuple[FloatArray, FloatArray, FloatArray]]:
    """Initial parameters (B, p), NLP parameters (B, 4 N) and the scaling ``(m, s, u0)`` (module doc)."""
    u0 = np.linalg.solve(K0, b0[..., None])[..., 0]
    s = np.median(np.linalg.norm(raw - u0[:, None, :], axis=-1), axis=1)
    v = (raw - u0[:, None, :]) / s[:, None, None]
    params = np.concatenate([v.transpose(0, 2, 1).reshape(len(v), -1), w], axis=1)
    theta0 = theta_of(K0 * (s / m)[:, None, None], (b0 - np.einsum("bij,bj->bi", K0, u0)) / m[:, None], model)
    f64 = np.float64
    return theta0.astype(f64), params.astype(f64), (m.astype(f64), np.asarray(s, dtype=f64), u0.astype(f64))


def denormalise(
    theta: FloatArray, scaling: tuple[FloatArray, FloatArray, FloatArray], model: GainModel
) -> tuple[FloatArray, FloatArray]:
    """``K`` (B, 3, 3) and ``b`` (B, 3) in physical units from normalised parameters."""
    m, s, u0 = scaling
    K = gains_of(theta, model) * (m / s)[:, None, None]
    return K, np.asarray(m[:, None] * theta[:, -3:] + np.einsum("bij,bj->bi", K, u0), dtype=float)


class FieldFitter:
    """Fits many units' accelerometers or magnetometers per call; solvers are built once and kept."""

    def __init__(self, limits: Limits | None = None) -> None:
        self._limits = limits or Limits()
        self._solvers: dict[tuple[GainModel, int], StackedSolver] = {}

    def solver(self, model: GainModel, n_poses: int) -> StackedSolver:
        key = (model, pose_bucket(n_poses))
        if key not in self._solvers:
            self._solvers[key] = StackedSolver(field_objective(model, key[1]))
        return self._solvers[key]

    def fit(self, jobs: Sequence[FieldJob]) -> list[SensorCalibration | FitFailure]:
        """Fit every job; each gets a calibration (PASS or FAIL) or a failure with its reason."""
        return [o.result for o in self.fit_outcomes(jobs)]

    def fit_outcomes(self, jobs: Sequence[FieldJob]) -> list[FieldOutcome]:
        """``fit``, with each calibration's parameter covariance (``FieldOutcome``)."""
        out: list[FieldOutcome | None] = [None] * len(jobs)
        groups: dict[tuple[GainModel, int], list[int]] = {}
        for i, job in enumerate(jobs):
            what = f"{job.sensor.value} dataset"
            try:
                check_samples(np.asarray(job.raw, dtype=float), what, job.raw_range)
                check_pose_count(len(job.raw), N_PARAMS[job.model], what)
                check_pose_noise(job, what)
            except FitRefusedError as exc:
                out[i] = FieldOutcome(FitFailure(sensor=job.sensor, model=job.model, reason=str(exc)), None)
                continue
            groups.setdefault((job.model, pose_bucket(len(job.raw))), []).append(i)
        for (model, n_b), members in groups.items():
            for i, result in zip(members, self._fit_group(model, n_b, [jobs[i] for i in members]), strict=True):
                out[i] = result
        return [o for o in out if o is not None]

    def _fit_group(self, model: GainModel, n_b: int, jobs: list[FieldJob]) -> list[FieldOutcome]:
        B = len(jobs)
        raw = np.empty((B, n_b, 3))
        w = np.zeros((B, n_b))
        for j, job in enumerate(jobs):
            n = len(job.raw)
            raw[j, :n] = job.raw
            raw[j, n:] = job.raw[0]  # padding: a real pose with zero weight keeps every norm finite
            w[j, :n] = 1.0
        m = np.array([job.m for job in jobs])
        results: list[FieldOutcome | None] = [None] * B
        ratio, directions = excitation(raw, w)
        K0, b0, on_ellipsoid = ellipsoid_guess(raw, w, m, model)
        if model is GainModel.FULL and not np.all(on_ellipsoid):
            # Poses along the axes alone leave the full quadric undetermined: start such units from the
            # diagonal fit, so that the cross-axis check names what is missing.
            Kd, bd, ok_d = ellipsoid_guess(raw, w, m, GainModel.DIAGONAL)
            redo = ~on_ellipsoid & ok_d
            K0[redo], b0[redo], on_ellipsoid[redo] = Kd[redo], bd[redo], True
        for j, job in enumerate(jobs):
            if job.initial is not None:
                Kj = np.asarray(job.initial[0], dtype=float)
                K0[j] = np.diag(Kj) if Kj.ndim == 1 else Kj
                b0[j] = np.asarray(job.initial[1], dtype=float)
                on_ellipsoid[j] = True
        refusals: list[str | None] = []
        for j, job in enumerate(jobs):
            what = f"{job.sensor.value} dataset"
            refusal = unexcited(ratio[j], directions[j], what)
            if refusal is None and not on_ellipsoid[j]:
                refusal = FitRefusedError(
                    f"{what}: the raw samples do not lie on an ellipsoid (the closed-form fit is not "
                    "positive definite); expected a stationary sensor in one homogeneous field seen from "
                    "many orientations. Check that the sensor was still at every pose and that no pose is "
                    "an outlier."
                )
            refusals.append(None if refusal is None else str(refusal))
        if model is GainModel.FULL:  # the cross-axis terms' excitation at the guess, every candidate at once
            cand = [j for j in range(B) if refusals[j] is None]
            if cand:
                J0 = field_jacobian(raw[cand], K0[cand], b0[cand], model) * w[cand][..., None]
                for j, inflation in zip(cand, cross_axis_inflation(J0), strict=True):
                    refusals[j] = cross_axis_refusal(inflation, f"{jobs[j].sensor.value} dataset")
        for j, job in enumerate(jobs):
            reason = refusals[j]
            if reason is not None:
                results[j] = FieldOutcome(FitFailure(sensor=job.sensor, model=model, reason=reason), None)
        live = [j for j in range(B) if results[j] is None]
        if live:
            sol = self._solve(model, n_b, raw[live], w[live], m[live], K0[live], b0[live])
            fitted = {live[k]: got for k, got in enumerate(sol) if not isinstance(got, str)}
            for k, j in enumerate(live):
                got = sol[k]
                if isinstance(got, str):
                    results[j] = FieldOutcome(FitFailure(sensor=jobs[j].sensor, model=model,
                                                         reason=f"{jobs[j].sensor.value} dataset: {got}"), None)
            if fitted:
                rows = list(fitted)
                # The Jacobian at every optimum (padding rows zeroed), its cross-axis excitation and the
                # inverse information (J^T J)^+ of the budget, for the group's fitted units at once.
                K = np.stack([got[0] for got in fitted.values()])
                b = np.stack([got[1] for got in fitted.values()])
                J = field_jacobian(raw[rows], K, b, model) * w[rows][..., None]
                inflation = cross_axis_inflation(J) if model is GainModel.FULL else np.zeros((len(rows), 0))
                info_inv = np.linalg.pinv(np.swapaxes(J, 1, 2) @ J)
                for i, (j, got) in enumerate(fitted.items()):
                    results[j] = self._record(jobs[j], *got, J[i, :len(jobs[j].raw)], inflation[i], info_inv[i])
        return [r for r in results if r is not None]

    def _solve(
        self, model: GainModel, n_b: int, raw: FloatArray, w: FloatArray, m: FloatArray,
        K0: FloatArray, b0: FloatArray,
    ) -> list[tuple[FloatArray, FloatArray, FloatArray, str, int] | str]:
        theta0, params, scaling = normalise(raw, w, m, K0, b0, model)
        sol = self.solver(model, n_b).solve(theta0, params)
        K, b = denormalise(sol.theta, scaling, model)
        resid = field_residuals(raw, K, b, m)
        out: list[tuple[FloatArray, FloatArray, FloatArray, str, int] | str] = []
        # Eq. 6 has the trap K -> 0, |b| = m that zeroes every residual; a gain that ends far from the
        # closed-form guess (Kt = 1) has fallen into it.
        drift = np.abs(sol.theta[:, :3])
        for j in range(len(raw)):
            if not sol.converged[j]:
                out.append("Ipopt did not converge; no calibration is given. The poses may be too few or "
                           "inconsistent (a moving or disturbed sensor).")
            elif np.any(drift[j] < 1 / MAX_GAIN_MOVE) or np.any(drift[j] > MAX_GAIN_MOVE):
                out.append(
                    "the fit collapsed to a degenerate solution (a gain moved by more than a factor "
                    f"{MAX_GAIN_MOVE:g} from the closed-form ellipsoid fit, towards K = 0, |b| = m); the poses do "
                    "not describe one field seen from many orientations. Check the sensor and the poses."
                )
            else:
                # The unit's own solve: its batch's status and iterations, or its own if solved alone.
                out.append((K[j], b[j], resid[j], str(sol.status[j]), int(sol.iterations[j])))
        return out

    def _record(
        self, job: FieldJob, K: FloatArray, b: FloatArray, residuals: FloatArray, status: str, iterations: int,
        J: FloatArray, inflation: FloatArray, info_inv: FloatArray,
    ) -> FieldOutcome:
        """One unit's record from its optimum, with the Jacobian ``J`` (N, p) there, its cross-axis
        ``inflation`` (full model; ``cross_axis_inflation``) and the inverse information ``(J^T J)^+``."""
        model = job.model
        raw = np.asarray(job.raw, dtype=float)
        n = len(raw)
        residuals = residuals[:n]
        refusal = cross_axis_refusal(inflation, f"{job.sensor.value} dataset") if model is GainModel.FULL else None
        if refusal is not None:
            return FieldOutcome(FitFailure(sensor=job.sensor, model=model, reason=refusal), None)
        budget = field_budget(J, residuals, raw, K, b, model, job.m, job.field_sd, job.field_source,
                              job.pose_sd, job.pose_n, info_inv=info_inv)
        rms = float(np.sqrt(np.mean(residuals**2)))
        max_abs = float(np.max(np.abs(residuals)))
        gain: list[float | None] | list[list[float]]
        gain = np.diag(K).tolist() if model is GainModel.DIAGONAL else K.tolist()
        gain_std, bias_std = record_std(budget.terms, model)
        note = "" if n > N_PARAMS[model] else "as many poses as parameters: the uncertainty cannot be estimated (NaN)"
        quality = FitQuality(
            n_samples=n, rms=rms, max_abs_residual=max_abs, gain_std=gain_std,
            bias_std=bias_std, solver_status=status, iterations=iterations,
            residual_unit=OUTPUT_UNITS[job.sensor], note=note,
            uncertainty_budget=record_terms(budget.terms, model),
        )
        return FieldOutcome(rate(SensorCalibration(
            sensor=job.sensor, model=model, gain=gain, bias=b.tolist(), bias_raw=bias_raw(K, b).tolist(),
            output_unit=OUTPUT_UNITS[job.sensor], quality=quality, verdict=Verdict.PASS,
        ), self._limits.sensor(job.sensor)), budget.direction_cov)


#: Largest variance inflation of a cross-axis term (its variance from the poses against that of an
#: orthogonal design of the same size) before the poses are said not to excite it: 20x the sd.
MAX_CROSS_AXIS_INFLATION = 400.0


def cross_axis_inflation(J: FloatArray) -> FloatArray:
    """Every parameter's variance inflation (B, p) from the Jacobians ``J`` (B, N, p) of ``B`` units (a row of
    zeros, a pose of zero weight, counts for nothing): the diagonal of ``(Jn^T Jn)^+`` with ``Jn`` the columns
    of ``J`` scaled to unit norm, 1 for an orthogonal design; infinite for a unit with a column of zeros. One
    unit's ``J`` (N, p) gives its (p,)."""
    if J.ndim == 2:
        return np.asarray(cross_axis_inflation(J[None])[0], dtype=float)
    norms = np.linalg.norm(J, axis=1)
    inflation = np.full(norms.shape, np.inf)
    ok = np.all(norms != 0, axis=1)
    if np.any(ok):
        Jn = J[ok] / norms[ok][:, None, :]
        inflation[ok] = np.diagonal(np.linalg.pinv(np.swapaxes(Jn, 1, 2) @ Jn), axis1=1, axis2=2)
    return inflation


def cross_axis_refusal(inflation: FloatArray, what: str) -> str | None:
    """Why the full model cannot be fitted from these poses, or None, from its parameters' variance
    inflations (``cross_axis_inflation``): its cross-axis terms need the field between two axes at some poses
    (a routine of poses along the axes alone leaves them unobservable)."""
    worst = 3 + int(np.argmax(inflation[3:6]))
    if inflation[worst] <= MAX_CROSS_AXIS_INFLATION:
        return None
    i, j = OFF_DIAGONAL[worst - 3]
    return (f"{what}: the poses do not excite the cross-axis term K_{'xyz'[i]}{'xyz'[j]} of the full model (its "
            f"variance is {inflation[worst]:.0f}x that of a balanced design, over {MAX_CROSS_AXIS_INFLATION:g}): "
            f"it needs poses with the field between the {'xyz'[i]} and {'xyz'[j]} axes. Add such poses (the "
            "report's 45-pose grid has them), or fit the diagonal model.")


@dataclass(frozen=True)
class FieldOutcome:
    """A fit's result and, for a calibration, the covariance of its parameters from the terms random between
    poses (theta order: diagonal gains, off-diagonal gains, bias), for the measured gyro turns."""

    result: SensorCalibration | FitFailure
    direction_cov: FloatArray | None
