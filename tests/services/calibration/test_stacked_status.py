"""Every unit of a batch carries the Ipopt status and iterations of the solve that gave it its answer."""

from __future__ import annotations

import casadi as ca
import numpy as np

from services.calibration._stacked import StackedSolver
from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.records import SensorCalibration
from shared.sensor_model import GainModel, SensorKind
from tests.services.calibration.conftest import static_raw
from tests.services.calibration.test_gyro import T, rotation

# Rosenbrock's valley: from (-1.2, 1) Ipopt needs about 20 iterations, near (1, 1) about 6.
STARTS = np.array([[0.9, 0.8], [-1.2, 1.0], [1.1, 1.2], [0.5, 0.3]])
HARD = 1


def rosenbrock(extra_params: int = 0) -> ca.Function:
    """``(1 - x)^2 + a (y - x^2)^2`` with ``a`` the first parameter; ``extra_params`` unused parameters
    make the problem as large as a many-pose fit, which sends a batch down the one-unit solver path."""
    theta = ca.SX.sym("theta", 2)
    p = ca.SX.sym("p", 1 + extra_params)
    return ca.Function("rosenbrock", [theta, p], [(1 - theta[0]) ** 2 + p[0] * (theta[1] - theta[0] ** 2) ** 2])


def _params(extra: int = 0) -> np.ndarray:
    return np.hstack([np.array([[100.0], [100.0], [100.0], [10.0]]), np.zeros((4, extra))])


def _alone(solver: StackedSolver, params: np.ndarray) -> list[tuple[str, int]]:
    out = []
    for j in range(len(STARTS)):
        one = solver.solve(STARTS[j:j + 1], params[j:j + 1])
        out.append((str(one.status[0]), int(one.iterations[0])))
    return out


def test_a_converged_stacked_batch_gives_every_unit_the_batch_figures() -> None:
    solver = StackedSolver(rosenbrock())
    sol = solver.solve(STARTS, _params())
    alone = _alone(solver, _params())
    assert sol.converged.all()
    assert list(sol.status) == ["Solve_Succeeded"] * 4
    # one shared solve: the iterations of the batch, at least as many as its hardest unit needs alone
    assert len(set(sol.iterations)) == 1
    assert sol.iterations[0] >= max(it for _, it in alone) > min(it for _, it in alone)


def test_units_solved_again_alone_carry_their_own_figures() -> None:
    # Too few iterations for the hard unit: the batch fails, every unit is solved again alone.
    solver = StackedSolver(rosenbrock(), max_iter=15)
    sol = solver.solve(STARTS, _params())
    alone = _alone(solver, _params())
    assert list(zip(sol.status, sol.iterations, strict=True)) == alone
    assert sol.status[HARD] == "Maximum_Iterations_Exceeded" and not sol.converged[HARD]
    assert sol.converged.sum() == 3 and len({it for _, it in alone}) > 1


def test_each_chunk_of_a_long_batch_carries_its_own_figures() -> None:
    solver = StackedSolver(rosenbrock(), max_batch=2)
    sol = solver.solve(STARTS, _params())
    first = solver.solve(STARTS[:2], _params()[:2])
    second = solver.solve(STARTS[2:], _params()[2:])
    assert list(sol.iterations) == [*first.iterations, *second.iterations]
    assert sol.iterations[0] != sol.iterations[2]


def test_large_problems_solve_unit_by_unit_with_their_own_figures() -> None:
    # 4 units x 30,001 parameters is past the stacked-NLP limit: the one-unit solvers on two threads.
    params = _params(30_000)
    solver = StackedSolver(rosenbrock(30_000), max_iter=15)
    sol = solver.solve(STARTS, params)
    assert list(zip(sol.status, sol.iterations, strict=True)) == _alone(solver, params)
    assert sol.status[HARD] == "Maximum_Iterations_Exceeded" and not sol.converged[HARD]
    np.testing.assert_allclose(sol.theta[sol.converged], 1.0, atol=1e-6)


def test_field_records_carry_their_own_iterations_on_the_unit_by_unit_path(rng: np.random.Generator) -> None:
    jobs = []
    for j in range(40):  # 40 x 405 poses: the one-unit solver path
        K, b = np.diag(rng.uniform(5e-4, 7e-4, 3)), rng.normal(scale=0.3, size=3)
        far = (np.diag(K) * 1.6, np.zeros(3)) if j == 7 else None  # a start that needs more iterations
        jobs.append(FieldJob(SensorKind.ACCEL, static_raw(rng, K, b, 9.8, n=405), initial=far))
    fitter = FieldFitter()
    batch = fitter.fit(jobs)
    for j in (0, 7, 8):
        res, alone = batch[j], fitter.fit([jobs[j]])[0]
        assert isinstance(res, SensorCalibration) and isinstance(alone, SensorCalibration)
        assert (res.quality.solver_status, res.quality.iterations) == (
            alone.quality.solver_status, alone.quality.iterations)
    iterations = [r.quality.iterations for r in batch if isinstance(r, SensorCalibration)]
    assert iterations[7] > iterations[0] >= 1


def test_gyro_records_carry_their_own_solves(rng: np.random.Generator) -> None:
    K = np.diag([0.0076, 0.0078, 0.0075])
    raws = {a: rotation(rng, K, a, 180.0, np.zeros(3), np.zeros(3), noise=1.0) for a in range(3)}
    diag = GyroJob({a: GyroRotation(r, 180.0, T) for a, r in raws.items()})
    full = GyroJob(diag.rotations, model=GainModel.FULL)
    fitter = GyroFitter()
    batch = fitter.fit([diag, full])
    for job, res in zip((diag, full), batch, strict=True):
        alone = fitter.fit([job])[0]
        assert isinstance(res, SensorCalibration) and isinstance(alone, SensorCalibration)
        # the full model's K S = D is nine equations in nine unknowns: solved exactly, no Ipopt
        expected = "Solve_Succeeded" if job is diag else "closed_form"
        assert res.quality.solver_status == alone.quality.solver_status == expected
        assert res.quality.iterations == alone.quality.iterations >= 0  # 0: the scaled start is exact
