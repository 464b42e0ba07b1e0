"""Gyroscope calibration (eq. 7-8) for batches of units.

For each axis ``a`` the unit is rotated by a known angle ``r`` about ``a``; with sampling period ``T``,

    min over k_a of [r - T sum_t (k_a u_a,t - b_a,t)]^2                        (7)
    b_a,t = b_a,0 + t/n (b_a,n - b_a,0)                                         (8)

where ``b_a,0`` and ``b_a,n`` come from the stationary means before and after the rotation (the first and
last rows of the dataset). With ``c = K u - b`` (eq. 1) a still sensor reads ``c = 0``, so the bias in
output units is ``b_a,t = k_a ubar_a,t``, ``ubar`` the raw stationary mean interpolated by eq. 8.

The full model replaces the three gains by a 3x3 matrix ``K`` from the three rotations:
``min over K of sum_a |r_a e_a - K S_a|^2`` with ``S_a = T sum_t (u_t - ubar_t)`` the bias-free integral
of rotation ``a``; it captures cross-axis sensitivity and misalignment.

Eq. 7 is quadratic in ``k``: Ipopt solves it in one Newton step, and the tests check it against the
closed form.

Uncertainty. Write the dataset's rows ``t = 0..n``: rows ``1..n-1`` are the ``m = n - 1`` rotation
samples, rows ``0`` and ``n`` the stationary means of ``n0`` and ``n1`` still samples. Eq. 8 makes
``ubar_t = (1 - t/n) u_0 + (t/n) u_n``, so with ``sum_{t=1}^{n-1} t/n = m/2``

    S = T sum_t (u_t - ubar_t) = T [sum_{t=1}^{n-1} u_t - (m/2) u_0 - (m/2) u_n]

and white noise of standard deviation ``sd(u)`` per raw sample gives

    var(S) = T^2 sd(u)^2 [m + (m/2)^2 (1/n0 + 1/n1)]

(the two means, of weight ``m/2`` each, are as noisy as their sample counts make them; ``sd(u)`` is
``noise_sd``, measured on the still samples, or else estimated from the rotation samples by
``rate_noise``). A sampling period known to ``sd(T)`` adds ``sd(T)/T`` in relative terms, since
``k = r / S`` (eq. 7) and ``S`` is proportional to ``T``. Both are propagated to the gains to first
order (``integral_sd``, ``_record``); the test suite checks their size by Monte-Carlo.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from services.calibration._checks import AXES, check_gyro_rotation, check_samples
from services.calibration._stacked import StackedSolver
from services.calibration.budget import record_std, record_terms
from services.calibration.gyro_budget import RotationInputs, bias_curvature, gyro_budget
from shared.errors import FitRefusedError
from shared.limits import Limits, rate
from shared.records import FitFailure, FitQuality, SensorCalibration, Verdict
from shared.sensor_model import OUTPUT_UNITS, FloatArray, GainModel, SensorKind


@dataclass(frozen=True)
class GyroRotation:
    """One rotation dataset: first and last rows are the stationary means, the rows between are logged
    during the rotation, all raw counts ``(x, y, z)``."""

    raw: FloatArray
    angle_deg: float = 180.0
    period_s: float = 1.0 / 256.0
    #: Standard deviation of the raw rate per axis, measured on the stationary samples, if known.
    noise_sd: FloatArray | None = None
    #: 1-sigma uncertainty of ``period_s`` (s); 0 when the period is taken as exact.
    period_sd_s: float = 0.0
    #: Raw samples averaged into the first and last rows ``(n0, n1)``; None when not known (a file that
    #: holds only the means), and then the means' noise is left out of the uncertainty (the note says so).
    still_counts: tuple[int, int] | None = None
    #: Standard uncertainty of ``angle_deg`` and where the angle comes from (measured against a field, or
    #: commanded with the rig's stated accuracy).
    angle_sd_deg: float = 0.0
    angle_source: str = "as given, taken as exact"
    #: The axis the rotation turned about, in the sensor frame (unit vector), where it was measured, and
    #: its direction's covariance (3x3, rad^2); None: the sensor axis itself, to ``axis_sd_rad`` every way.
    axis_vector: FloatArray | None = None
    axis_sd_rad: float = 0.0
    axis_cov: FloatArray | None = None


@dataclass(frozen=True)
class GyroJob:
    """One unit's gyroscope: a rotation about one or more axes (0 = x, 1 = y, 2 = z)."""

    rotations: Mapping[int, GyroRotation]
    model: GainModel = GainModel.DIAGONAL
    raw_range: tuple[float, float] | None = None
    #: The bias over the run: still means' times (s), raw means (W, 3) and their noise (W, 3), for the
    #: curvature eq. 8's straight line leaves out (``gyro_budget.bias_curvature``); None: not known.
    bias_track: tuple[FloatArray, FloatArray, FloatArray] | None = None


def interpolated_bias(raw: FloatArray) -> FloatArray:
    """Eq. 8 in raw counts for every row: from the first row's mean to the last row's mean."""
    n = raw.shape[0] - 1
    t = np.arange(n + 1)[:, None] / n
    return np.asarray(raw[0] + t * (raw[-1] - raw[0]), dtype=float)


def rate_noise(raw: FloatArray) -> FloatArray:
    """White-noise standard deviation per axis from second differences of the rotation samples.

    Second differences cancel the smooth part of the motion (var = 6 sd^2 for white noise); the median
    keeps the jerk at the start and end of a move from dominating. Used when the stationary samples
    themselves are not at hand (a file holds only their means).
    """
    d2 = np.diff(raw[1:-1], n=2, axis=0)
    if len(d2) < 2:
        return np.zeros(3)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return np.asarray(1.4826 * mad / np.sqrt(6.0), dtype=float)


def integral_sd(noise_sd: FloatArray, n_rows: int, period_s: float,
                still_counts: tuple[int, int] | None) -> FloatArray:
    """Standard deviation per axis of ``S = T sum_t (u_t - ubar_t)`` (raw counts * s) from white noise of
    ``noise_sd`` per raw sample, for a dataset of ``n_rows`` rows (module doc).

    ``m = n_rows - 2`` rotation samples contribute ``m sd^2``; each stationary mean enters with weight
    ``m/2`` (eq. 8) and variance ``sd^2 / n0`` (``/ n1``). With ``still_counts`` None the means count as
    exact: the result is then a lower bound.
    """
    m = max(n_rows - 2, 1)
    weight = float(m)
    if still_counts is not None:
        n0, n1 = still_counts
        weight += (m / 2) ** 2 * (1 / n0 + 1 / n1)
    return np.asarray(period_s * np.asarray(noise_sd, dtype=float) * np.sqrt(weight), dtype=float)


def eq7_objective() -> ca.Function:
    """Eq. 7 for one axis, divided by r^2, in the gain scaled by a nominal ``k_s``.

    With ``b_t = k ubar_t`` the sum ``sum_t (k u_t - b_t)`` is ``k sum_t (u_t - ubar_t)``, so the data
    enter through that one sum ``D``: parameters ``D`` and ``T k_s / r``. Every rotation, whatever its
    length, is then the same problem shape and one solver serves them all.
    """
    kt = ca.SX.sym("kt")
    p = ca.SX.sym("p", 2)
    integral = p[1] * (kt * p[0])
    return ca.Function("eq7", [kt, p], [(1 - integral) ** 2])


@dataclass
class _Axis:
    job: int
    axis: int
    rotation: GyroRotation
    raw: FloatArray
    ubar: FloatArray
    integral: FloatArray  # S: T sum_t (u_t - ubar_t), all three axes, raw counts * s
    integral_sd: FloatArray  # sd of S per axis from the sample noise (integral_sd)
    noise: FloatArray  # white-noise sd per raw sample and axis


_SENSOR_AXES = np.eye(3)


def _axis_vector(a: _Axis) -> FloatArray:
    if a.rotation.axis_vector is not None:
        return np.asarray(a.rotation.axis_vector, dtype=float)
    e: FloatArray = _SENSOR_AXES[a.axis].copy()
    return e


class GyroFitter:
    """Fits many units' gyroscopes per call; one solver per sample-count bucket, built once."""

    def __init__(self, limits: Limits | None = None) -> None:
        self._limits = limits or Limits()
        self.axis_solver = StackedSolver(eq7_objective())

    def fit(self, jobs: Sequence[GyroJob]) -> list[SensorCalibration | FitFailure]:
        failures: dict[int, str] = {}
        axes: list[_Axis] = []
        for i, job in enumerate(jobs):
            try:
                axes.extend(self._prepare(i, job))
            except FitRefusedError as exc:
                failures[i] = str(exc)
        gains: dict[tuple[int, int], float] = {}
        converged: dict[int, bool] = {}
        solves: dict[int, list[tuple[str, int]]] = {}  # each unit's own axis solves: status, iterations
        if axes:
            k, ok, st, it = self._solve_axes(axes)
            for a, kj, okj, stj, itj in zip(axes, k, ok, st, it, strict=True):
                gains[(a.job, a.axis)] = kj
                converged[a.job] = converged.get(a.job, True) and bool(okj)
                solves.setdefault(a.job, []).append((str(stj), int(itj)))
        by_job: dict[int, list[_Axis]] = {}  # each unit's rotations, by axis (``_prepare``'s order)
        for a in axes:
            by_job.setdefault(a.job, []).append(a)
        full_jobs = [i for i, j in enumerate(jobs) if j.model is GainModel.FULL and i not in failures]
        full_K: dict[int, FloatArray | None] = {}
        if full_jobs:
            full_K, full_solves = self._solve_full(full_jobs, by_job)
            solves.update({i: [s] for i, s in full_solves.items()})  # the full model's own solve
        results: list[SensorCalibration | FitFailure] = []
        for i, job in enumerate(jobs):
            if i in failures:
                results.append(FitFailure(sensor=SensorKind.GYRO, model=job.model, reason=failures[i]))
                continue
            mine = by_job.get(i, [])
            solved = converged.get(i, False) and (job.model is GainModel.DIAGONAL or full_K.get(i) is not None)
            if not solved:
                results.append(FitFailure(
                    sensor=SensorKind.GYRO, model=job.model,
                    reason="Ipopt did not converge on the gyroscope fit; no calibration is given.",
                ))
                continue
            # A unit's status is that of its own solves (one per axis, or the full model's); its
            # iterations the largest of them.
            statuses = sorted({st for st, _ in solves[i]})
            results.append(self._record(job, mine, gains, full_K.get(i), ",".join(statuses),
                                        max(it for _, it in solves[i])))
        return results

    def _prepare(self, i: int, job: GyroJob) -> list[_Axis]:
        if not job.rotations:
            raise FitRefusedError("gyroscope job has no rotation dataset; expected one per axis to calibrate.")
        if job.model is GainModel.FULL and sorted(job.rotations) != [0, 1, 2]:
            raise FitRefusedError(
                "the full gyroscope model needs rotations about x, y and z; got "
                + ", ".join(AXES[a] for a in sorted(job.rotations)) + ". Add the missing rotations or "
                "use the diagonal model."
            )
        out = []
        for axis, rot in sorted(job.rotations.items()):
            what = f"gyro {AXES[axis]} rotation"
            raw = np.asarray(rot.raw, dtype=float)
            check_samples(raw, what, job.raw_range)
            check_gyro_rotation(raw, axis, what)
            if rot.angle_deg == 0 or rot.period_s <= 0:
                raise FitRefusedError(f"{what}: angle {rot.angle_deg} deg and period {rot.period_s} s; expected a "
                                 "non-zero angle and a positive sampling period.")
            if not (np.isfinite(rot.period_sd_s) and rot.period_sd_s >= 0):
                raise FitRefusedError(f"{what}: period uncertainty {rot.period_sd_s} s; expected a finite "
                                      "standard deviation >= 0 (0 when the period is exact).")
            if rot.still_counts is not None and min(rot.still_counts) < 1:
                raise FitRefusedError(f"{what}: still sample counts {rot.still_counts}; expected the number of "
                                      "samples (>= 1) averaged into the first and last rows, or None.")
            ubar = interpolated_bias(raw)
            integral = rot.period_s * (raw - ubar).sum(axis=0)
            noise = rate_noise(raw) if rot.noise_sd is None else np.asarray(rot.noise_sd, dtype=float)
            sd_S = integral_sd(noise, len(raw), rot.period_s, rot.still_counts)
            out.append(_Axis(i, axis, rot, raw, ubar, integral, sd_S, noise))
        return out

    def _solve_axes(self, group: list[_Axis]) -> tuple[list[float], np.ndarray, np.ndarray, np.ndarray]:
        rows, theta0, scales = [], [], []
        for a in group:
            d = a.raw[:, a.axis] - a.ubar[:, a.axis]
            # Nominal gain from the size of the rotation alone (no sign): the solver finds the rest.
            k_s = abs(a.rotation.angle_deg) / (a.rotation.period_s * float(np.abs(d).sum()) or 1.0)
            rows.append([float(d.sum()), a.rotation.period_s * k_s / a.rotation.angle_deg])
            theta0.append([1.0])
            scales.append(k_s)
        sol = self.axis_solver.solve(np.array(theta0), np.array(rows))
        return (sol.theta[:, 0] * np.array(scales)).tolist(), sol.converged, sol.status, sol.iterations

    def _solve_full(
        self, jobs: list[int], by_job: dict[int, list[_Axis]]
    ) -> tuple[dict[int, FloatArray | None], dict[int, tuple[str, int]]]:
        """``K S = D`` (module doc) with ``D = [r_a n_a]``: nine equations in nine unknowns, solved exactly."""
        gains: dict[int, FloatArray | None] = {}
        solves: dict[int, tuple[str, int]] = {}
        for i in jobs:
            mine = sorted(by_job[i], key=lambda a: a.axis)
            S = np.column_stack([a.integral for a in mine])
            D = np.column_stack([a.rotation.angle_deg * _axis_vector(a) for a in mine])
            if np.linalg.cond(S) > 1e8:
                gains[i], solves[i] = None, ("singular", 0)
                continue
            gains[i], solves[i] = np.asarray(np.linalg.solve(S.T, D.T).T, dtype=float), ("closed_form", 0)
        return gains, solves

    def _record(
        self, job: GyroJob, mine: list[_Axis], gains: dict[tuple[int, int], float], K: FloatArray | None,
        status: str, iterations: int,
    ) -> SensorCalibration:
        stationary = np.array([row for a in mine for row in (a.raw[0], a.raw[-1])])
        bias_raw = stationary.mean(axis=0)
        model = GainModel.DIAGONAL if K is None else GainModel.FULL
        gain: list[float | None] | list[list[float]]
        if K is None:
            diag: list[float | None] = [gains.get((mine[0].job, ax)) for ax in range(3)]
            residuals = [gains[(a.job, a.axis)] * a.integral[a.axis] - a.rotation.angle_deg for a in mine]
            K_used = np.diag([0.0 if d is None else d for d in diag])
            gain = diag
            bias: list[float | None] = [None if d is None else d * bias_raw[ax] for ax, d in enumerate(diag)]
        else:
            S = np.column_stack([a.integral for a in mine])
            D = np.column_stack([a.rotation.angle_deg * _axis_vector(a) for a in mine])
            residuals = list((K @ S - D).ravel())
            K_used = K
            gain = K.tolist()
            bias = (K @ bias_raw).tolist()
        terms = gyro_budget(K_used, [_inputs(a) for a in mine], bias_raw, _bias_sem(mine), _period_rel(mine),
                            _curvature(job), model)
        gain_std, bias_std = record_std(terms, model)
        if K is None:  # an axis not fitted has no uncertainty either
            gain_std = [sd if d is not None else None  # type: ignore[assignment]
                        for sd, d in zip(gain_std, gain, strict=True)]
            bias_std = [sd if d is not None else None for sd, d in zip(bias_std, bias, strict=True)]
        res = np.asarray(residuals, dtype=float)
        rms = float(np.sqrt(np.mean(res**2)))
        max_abs = float(np.max(np.abs(res)))
        note = ("bias: the mean over the rotations' still windows (it drifts: see the still checks); eq. 7's r: "
                + "; ".join(f"{AXES[a.axis]} {a.rotation.angle_source}" for a in mine))
        unknown = [AXES[a.axis] for a in mine if a.rotation.still_counts is None]
        if unknown:
            note += (f"; gain_std leaves out the noise of the stationary means of rotation(s) {', '.join(unknown)} "
                     "(the number of samples averaged into them is not known), so it understates the uncertainty")
        quality = FitQuality(
            n_samples=int(sum(len(a.raw) for a in mine)), rms=rms, max_abs_residual=max_abs,
            gain_std=gain_std, bias_std=bias_std, solver_status=status, iterations=iterations,
            residual_unit="deg (final integrated angle minus r)", note=note,
            uncertainty_budget=record_terms(terms, model),
        )
        return rate(SensorCalibration(
            sensor=SensorKind.GYRO, model=job.model, gain=gain, bias=bias, bias_raw=bias_raw.tolist(),
            output_unit=OUTPUT_UNITS[SensorKind.GYRO], quality=quality, verdict=Verdict.PASS,
        ), self._limits.gyro)


def _inputs(a: _Axis) -> RotationInputs:
    rot = a.rotation
    return RotationInputs(
        axis=a.axis, S=a.integral, S_noise_sd=a.integral_sd, r_deg=rot.angle_deg, r_sd_deg=rot.angle_sd_deg,
        r_source=rot.angle_source, n=_axis_vector(a), n_cov=_axis_cov(a),
        duration_s=(len(a.raw) - 2) * rot.period_s, rows=len(a.raw) - 2, period_s=rot.period_s,
        still_s=tuple(n * rot.period_s for n in (rot.still_counts or (0, 0))),  # type: ignore[arg-type]
        quantised=_quantised(a))


def _axis_cov(a: _Axis) -> FloatArray:
    if a.rotation.axis_cov is not None:
        return np.asarray(a.rotation.axis_cov, dtype=float)
    n = _axis_vector(a)
    return np.asarray(a.rotation.axis_sd_rad**2 * (_SENSOR_AXES - np.outer(n, n)), dtype=float)


def _quantised(a: _Axis) -> np.ndarray:
    """Per gyro axis, whether the ADC step stays in the rotation's samples: the noise is under half a count
    and the samples are whole counts (the latter only looked at where some axis is that quiet)."""
    quiet = np.asarray(a.noise < 0.5)
    return quiet & _integer_counts(a.raw) if quiet.any() else quiet


def _integer_counts(raw: FloatArray) -> bool:
    """Whether the rotation samples are an ADC's whole counts (then a quiet sensor's step is not dithered)."""
    inner = raw[1:-1]
    return bool(np.all(inner == np.round(inner)))


def _bias_sem(mine: list[_Axis]) -> FloatArray:
    """Noise of the raw bias, the mean of every still mean: ``sd sqrt(sum_j 1/n_j) / W`` per axis."""
    total = np.zeros(3)
    for a in mine:
        counts = a.rotation.still_counts or (1, 1)
        total = total + a.noise**2 * (1 / counts[0] + 1 / counts[1])
    return np.asarray(np.sqrt(total) / (2 * len(mine)), dtype=float)


def _period_rel(mine: list[_Axis]) -> float:
    """The rotations share the unit's clock: the largest relative period uncertainty among them."""
    return max(a.rotation.period_sd_s / a.rotation.period_s for a in mine)


def _curvature(job: GyroJob) -> FloatArray | None:
    if job.bias_track is None:
        return None
    t, means, sems = job.bias_track
    return bias_curvature(t, means, sems)
