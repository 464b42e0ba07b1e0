"""Fits per second of the calibration core against two baselines measured in the same run.

(a) naive: build a CasADi/Ipopt NLP with the data inside and solve it, for every fit;
(b) linecal: the batched path the solver service uses (one stacked NLP per batch, built once);
(c) scipy.optimize.least_squares (Levenberg-Marquardt) on the same residuals, one fit at a time;
(d) one Ipopt solver for one unit, built once with the data as parameters, called once per unit;
(e) the same one-unit solver mapped over the batch on 2 threads (CasADi ``map``, one call per batch).
All three start from the same closed-form guess and solve the same normalised problem, so their answers
should agree; the largest relative difference of the parameters is printed beside the rates.

    python bench/fits.py [--batch 100] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from services.calibration._ellipsoid import ellipsoid_guess
from services.calibration.field import FieldFitter, FieldJob, denormalise, field_objective, normalise
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation, interpolated_bias
from shared.records import SensorCalibration
from shared.sensor_model import GainModel, SensorKind

IPOPT = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10}


def static_units(rng: np.random.Generator, n_units: int, n_poses: int) -> list[np.ndarray]:
    units = []
    for _ in range(n_units):
        d = rng.normal(size=(n_poses, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        K = np.diag(rng.uniform(5.5e-4, 6.5e-4, 3))
        b = rng.normal(scale=0.3, size=3)
        units.append(np.linalg.solve(K, (9.8 * d + b).T).T + rng.normal(scale=2.0, size=(n_poses, 3)))
    return units


def gyro_units(rng: np.random.Generator, n_units: int, n: int = 500, T: float = 1 / 256) -> list[np.ndarray]:
    units = []
    t = np.arange(n) / (n - 1)
    for _ in range(n_units):
        k = rng.uniform(0.007, 0.008)
        raw = np.zeros((n, 3))
        profile = np.sin(np.pi * t) ** 2
        raw[:, 0] = profile * 180.0 / (profile.sum() * T) / k + rng.normal(scale=2.0, size=n) + 20 * t
        raw[0, 0], raw[-1, 0] = 0.0, 20.0
        units.append(raw)
    return units


def timed(fn: Callable[[], list[np.ndarray]], repeat: int) -> tuple[float, list[np.ndarray]]:
    best = np.inf
    out: list[np.ndarray] = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def field_methods(units: list[np.ndarray]) -> dict[str, Callable[[], list[np.ndarray]]]:
    model = GainModel.DIAGONAL
    n = units[0].shape[0]
    raw = np.stack(units)
    w = np.ones(raw.shape[:2])
    m = np.full(len(units), 9.8)
    K0, b0, _ = ellipsoid_guess(raw, w, m, model)
    theta0, params, scaling = normalise(raw, w, m, K0, b0, model)
    f = field_objective(model, n)
    theta = ca.SX.sym("theta", 6)

    def physical(thetas: np.ndarray) -> list[np.ndarray]:
        K, b = denormalise(thetas, scaling, model)
        return [np.r_[np.diag(Kj), bj] for Kj, bj in zip(K, b, strict=True)]

    def naive() -> list[np.ndarray]:
        out = []
        for j in range(len(units)):
            nlp = {"x": theta, "f": f(theta, ca.DM(params[j]))}
            solver = ca.nlpsol("naive", "ipopt", nlp, IPOPT)
            out.append(np.asarray(solver(x0=theta0[j])["x"]).ravel())
        return physical(np.vstack(out))

    fitter = FieldFitter()
    jobs = [FieldJob(SensorKind.ACCEL, u) for u in units]

    def batched() -> list[np.ndarray]:
        res = fitter.fit(jobs)
        assert all(isinstance(r, SensorCalibration) for r in res)
        return [np.r_[r.gain, r.bias] for r in res if isinstance(r, SensorCalibration)]

    def scipy_lm() -> list[np.ndarray]:
        out = []
        for j in range(len(units)):
            V = params[j, : 3 * n].reshape(3, n).T

            def resid(th: np.ndarray, V: np.ndarray = V) -> np.ndarray:
                return np.asarray(1 - np.linalg.norm(V * th[:3] - th[3:], axis=1))

            out.append(least_squares(resid, theta0[j], method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14).x)
        return physical(np.vstack(out))

    p_sym = ca.SX.sym("p", params.shape[1])
    one = ca.nlpsol("one", "ipopt", {"x": theta, "p": p_sym, "f": f(theta, p_sym)}, IPOPT)
    mapped = one.map(len(units), "thread", 2)

    def reused() -> list[np.ndarray]:
        return physical(np.vstack([np.asarray(one(x0=theta0[j], p=params[j])["x"]).ravel()
                                   for j in range(len(units))]))

    def mapped_threads() -> list[np.ndarray]:
        return physical(np.asarray(mapped(x0=theta0.T, p=params.T)["x"]).T)

    t0 = time.perf_counter()
    fitter.solver(model, n).warm(len(units))
    print(f"    (batched solver for {len(units)} x {n} poses built once in {time.perf_counter() - t0:.2f} s)")
    return {"(a) naive nlpsol per fit": naive, "(b) linecal batched": batched, "(c) scipy least_squares": scipy_lm,
            "(d) one-unit Ipopt re-used": reused, "(e) (d) mapped, 2 threads": mapped_threads}


def gyro_methods(units: list[np.ndarray], T: float = 1 / 256) -> dict[str, Callable[[], list[np.ndarray]]]:
    k = ca.SX.sym("k")

    def naive() -> list[np.ndarray]:
        out = []
        for raw in units:
            d = raw[:, 0] - interpolated_bias(raw)[:, 0]
            f = ((180.0 - T * ca.sum1(k * ca.DM(d))) / 180.0) ** 2  # eq. 7 with the bias of eq. 8
            solver = ca.nlpsol("naive", "ipopt", {"x": k, "f": f}, IPOPT)
            out.append(np.asarray(solver(x0=1.0)["x"]).ravel())
        return out

    fitter = GyroFitter()
    jobs = [GyroJob({0: GyroRotation(raw, 180.0, T)}) for raw in units]

    def batched() -> list[np.ndarray]:
        return [np.array([r.gain[0]]) for r in fitter.fit(jobs) if isinstance(r, SensorCalibration)]

    def scipy_lm() -> list[np.ndarray]:
        out = []
        for raw in units:
            d = raw[:, 0] - interpolated_bias(raw)[:, 0]
            out.append(least_squares(lambda kk, d=d: [(180.0 - T * kk[0] * d.sum()) / 180.0], [1e-3],
                                     method="lm", xtol=1e-14, ftol=1e-14).x)
        return out

    fitter.fit(jobs[:1])
    fitter.axis_solver.warm(len(units))
    return {"(a) naive nlpsol per fit": naive, "(b) linecal batched": batched, "(c) scipy least_squares": scipy_lm}


def report(title: str, methods: dict[str, Callable[[], list[np.ndarray]]], n_fits: int, repeat: int) -> None:
    results = {name: timed(fn, repeat) for name, fn in methods.items()}
    base_name = next(iter(results))
    base_t, base_x = results[base_name]
    print(f"  {title}")
    print(f"    {'method':<30}{'fits/s':>10}{'vs (a)':>9}{'max rel diff vs (a)':>22}")
    for name, (t, x) in results.items():
        diff = max(float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300))) for a, b in zip(base_x, x, strict=True))
        print(f"    {name:<30}{n_fits / t:>10.0f}{base_t / t:>8.1f}x{diff:>22.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    print(f"calibration core, batch of {args.batch} units, best of {args.repeat}")
    for n in (45, 405):
        units = static_units(rng, args.batch, n)
        report(f"accelerometer, N = {n} static poses (eq. 6, diagonal)", field_methods(units), args.batch, args.repeat)
    report("gyroscope, 500-sample rotation (eq. 7-8)", gyro_methods(gyro_units(rng, args.batch)), args.batch,
           args.repeat)


if __name__ == "__main__":
    main()
