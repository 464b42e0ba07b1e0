"""One Ipopt NLP for a whole batch of independent units, built once per shape and re-used.

The per-unit objective ``f(theta, p)`` is a CasADi function; a batch of ``B`` units is the block-sparse
NLP ``min sum_j f(theta_j, p_j)`` whose data ``p_j`` enter as NLP parameters, so the solver is built once
per (objective, batch size) and every later batch only passes numbers. Measured in ``bench/fits.py``:
for the routine's 45 poses this beats a re-used one-unit solver (also mapped on two threads) because
Ipopt's fixed cost per call (~300 us) is paid once per batch. For large problems (hundreds of poses)
the stacked NLP is slow to build, and one unit's solver run over the batch on two threads wins.
Batch sizes are rounded up to powers of two (padding repeats the first unit) so a service sees only a
handful of shapes, and batches beyond ``max_batch`` (8) are solved in chunks of it: a stacked NLP's build
grows with its size (0.6 s for all four shapes up to 8 units at 45 poses, 5.8 s up to 64) while its solve
per unit hardly shrinks beyond 8, so every shape is built at start-up (``warm``) and none on a run's
critical path.

A stacked NLP couples its units through the common convergence test, so every unit's own gradient is
checked afterwards and a unit that did not converge is solved again alone.

Every unit carries the status and iteration count of the solve that gave it its answer:

- a unit of a stacked NLP whose own gradient test passed (and whose batch converged) carries the
  batch's Ipopt status and the batch's iteration count. Its iterations are therefore those of the shared
  solve, the Newton steps it took together with the rest of its batch: an upper bound on what it would
  have needed alone, not its own count;
- a unit solved again alone carries that solve's status and iterations;
- a unit of a large batch (the one-unit solver path) carries its own solve's status and iterations.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from shared.errors import SolverError
from shared.sensor_model import FloatArray

#: Ipopt converged, or stopped at round-off with a step too small to matter (we then check the gradient).
_CONVERGED = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small"}


#: Largest chunk (parameters x units) built as one stacked NLP; beyond it (8 units of more than about 150
#: poses) one unit's solver runs over the batch on two threads instead.
_SX_LIMIT = 5_000
#: Threads (each with its own one-unit solver) for large batches: the line server's two cores.
_THREADS = 2


def _bucket(n: int) -> int:
    size = 1
    while size < n:
        size *= 2
    return size


@dataclass(frozen=True)
class StackedSolution:
    """Per unit (row): the answer, whether its own gradient test passed, and the Ipopt status and
    iteration count of the solve that gave it its answer (module doc)."""

    theta: FloatArray  # (B, n_theta)
    converged: np.ndarray  # (B,) bool, per-unit gradient test and solver status
    status: np.ndarray  # (B,) str, Ipopt return status
    iterations: np.ndarray  # (B,) int, Ipopt iterations (for a stacked unit: its batch's)


@dataclass(frozen=True)
class _Run:
    theta: FloatArray
    status: np.ndarray
    iterations: np.ndarray


def _stats(solver: ca.Function) -> tuple[str, int]:
    stats = solver.stats()
    return str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))


class StackedSolver:
    """Solve ``min_theta f(theta, p)`` for many ``p`` at once with Ipopt.

    One caller at a time (the solver service fits from one thread): a solver's stats are those of its
    last call, so concurrent calls would mix up the units' figures."""

    def __init__(self, objective: ca.Function, *, tol: float = 1e-10, grad_tol: float = 1e-7,
                 max_batch: int = 8, max_iter: int = 200) -> None:
        self._f = objective
        self.n_theta = objective.size1_in(0)
        self.n_param = objective.size1_in(1)
        theta = ca.SX.sym("theta", self.n_theta)
        p = ca.SX.sym("p", self.n_param)
        self._grad = ca.Function("grad", [theta, p], [ca.gradient(objective(theta, p), theta)])
        self._tol = tol
        self._grad_tol = grad_tol
        self._max_batch = max_batch
        self._max_iter = max_iter
        self._solvers: dict[int, ca.Function] = {}
        self._unit_solvers: list[ca.Function] = []

    def _opts(self) -> dict[str, Any]:
        return {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": self._tol,
            "ipopt.max_iter": self._max_iter,
        }

    def _per_unit(self, batch: int) -> bool:
        # A stacked NLP this large is slow to build (18 s at 128 x 416 poses as SX) or slow to solve (as
        # MX); one unit's solver run over the batch on two threads is faster here.
        return self.n_param * batch > _SX_LIMIT

    def _solver(self, batch: int) -> ca.Function:
        if batch not in self._solvers:
            try:
                X = ca.SX.sym("X", self.n_theta, batch)
                P = ca.SX.sym("P", self.n_param, batch)
                f = ca.sum2(self._f.map(batch)(X, P))
                self._solvers[batch] = ca.nlpsol(f"stacked{batch}", "ipopt",
                                                 {"x": ca.vec(X), "p": ca.vec(P), "f": f}, self._opts())
            except RuntimeError as exc:
                raise SolverError(f"could not build the Ipopt solver for a batch of {batch}: {exc}") from exc
        return self._solvers[batch]

    def _units(self) -> list[ca.Function]:
        """One one-unit solver per thread: a CasADi function keeps the stats of its last call only, so
        a solver called from one thread alone gives every unit its own status and iterations (a CasADi
        ``map`` over threads returns no per-instance stats)."""
        if not self._unit_solvers:
            theta = ca.SX.sym("theta", self.n_theta)
            p = ca.SX.sym("p", self.n_param)
            try:
                self._unit_solvers = [
                    ca.nlpsol(f"unit{k}", "ipopt", {"x": theta, "p": p, "f": self._f(theta, p)}, self._opts())
                    for k in range(_THREADS)
                ]
            except RuntimeError as exc:
                raise SolverError(f"could not build the one-unit Ipopt solver: {exc}") from exc
        return self._unit_solvers

    def warm(self, batch: int) -> None:
        """Build now (start-up), not on the first job, every solver a batch of up to ``batch`` units uses:
        each power-of-two size up to it (a smaller batch, or a chunk's remainder, pads to one of them)."""
        top = _bucket(min(batch, self._max_batch))
        if self._per_unit(top):
            self._units()
        size = 1
        while size <= top and not self._per_unit(size):
            self._solver(size)
            size *= 2

    def solve(self, theta0: FloatArray, params: FloatArray) -> StackedSolution:
        """Solve every row of ``params`` starting from the matching row of ``theta0``."""
        theta0 = np.atleast_2d(np.asarray(theta0, dtype=float))
        params = np.atleast_2d(np.asarray(params, dtype=float))
        n = theta0.shape[0]
        parts = [self._solve_chunk(theta0[start:start + self._max_batch], params[start:start + self._max_batch])
                 for start in range(0, n, self._max_batch)]
        return StackedSolution(
            np.vstack([s.theta for s in parts]), np.concatenate([s.converged for s in parts]),
            np.concatenate([s.status for s in parts]), np.concatenate([s.iterations for s in parts]),
        )

    def _run_stacked(self, theta0: FloatArray, params: FloatArray) -> _Run:
        n = theta0.shape[0]
        batch = _bucket(n)
        pad = batch - n
        if pad:
            theta0 = np.vstack([theta0, np.repeat(theta0[:1], pad, axis=0)])
            params = np.vstack([params, np.repeat(params[:1], pad, axis=0)])
        solver = self._solver(batch)
        try:
            sol = solver(x0=theta0.ravel(), p=params.ravel())
        except RuntimeError as exc:
            raise SolverError(f"Ipopt failed on a batch of {n}: {exc}") from exc
        status, iters = _stats(solver)
        theta = np.asarray(sol["x"], dtype=float).reshape(batch, self.n_theta)[:n]
        return _Run(theta, np.full(n, status, dtype=object), np.full(n, iters, dtype=int))

    def _run_units(self, theta0: FloatArray, params: FloatArray) -> _Run:
        n = theta0.shape[0]
        solvers = self._units()
        theta = np.empty((n, self.n_theta))
        status = np.empty(n, dtype=object)
        iters = np.empty(n, dtype=int)

        def work(k: int) -> None:
            # Each thread owns one solver, so its stats after a call are that unit's; Ipopt runs outside
            # the interpreter lock, so the two threads solve at the same time.
            solver = solvers[k]
            for j in range(k, n, len(solvers)):
                try:
                    sol = solver(x0=theta0[j], p=params[j])
                except RuntimeError as exc:
                    raise SolverError(f"Ipopt failed on unit {j} of a batch of {n}: {exc}") from exc
                theta[j] = np.asarray(sol["x"], dtype=float).ravel()
                status[j], iters[j] = _stats(solver)

        with ThreadPoolExecutor(max_workers=len(solvers)) as pool:
            for done in [pool.submit(work, k) for k in range(len(solvers))]:
                done.result()  # re-raises a worker's SolverError here
        return _Run(theta, status, iters)

    def _gradient_ok(self, theta: FloatArray, params: FloatArray) -> np.ndarray:
        g = np.asarray(self._grad.map(theta.shape[0])(theta.T, params.T), dtype=float)
        return np.asarray(np.all(np.isfinite(theta), axis=1) & (np.max(np.abs(g), axis=0) <= self._grad_tol))

    def _converged(self, run: _Run, params: FloatArray) -> np.ndarray:
        status_ok = np.array([s in _CONVERGED for s in run.status], dtype=bool)
        return np.asarray(self._gradient_ok(run.theta, params) & status_ok)

    def _solve_chunk(self, theta0: FloatArray, params: FloatArray) -> StackedSolution:
        if self._per_unit(_bucket(theta0.shape[0])):
            run = self._run_units(theta0, params)  # every unit already solved alone
            return StackedSolution(run.theta, self._converged(run, params), run.status, run.iterations)
        run = self._run_stacked(theta0, params)
        ok = self._converged(run, params)
        # Units the shared run did not bring to a stationary point get a run of their own, and its figures.
        for j in np.flatnonzero(~ok):
            alone = self._run_stacked(theta0[j:j + 1], params[j:j + 1])
            run.theta[j] = alone.theta[0]
            run.status[j] = alone.status[0]
            run.iterations[j] = alone.iterations[0]
            ok[j] = bool(self._converged(alone, params[j:j + 1])[0])
        return StackedSolution(run.theta, ok, run.status, run.iterations)
