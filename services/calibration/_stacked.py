"""One Ipopt NLP for a whole batch of independent units, built once per shape and re-used.

The per-unit objective ``f(theta, p)`` is a CasADi function; a batch of ``B`` units is the block-sparse
NLP ``min sum_j f(theta_j, p_j)`` whose data ``p_j`` enter as NLP parameters, so the solver is built once
per (objective, batch size) and every later batch only passes numbers. Measured in ``bench/fits.py``:
for the routine's 45 poses this beats a re-used one-unit solver (also mapped on two threads) because
Ipopt's fixed cost per call (~300 us) is paid once per batch. For large problems (hundreds of poses)
the stacked NLP is slow to build, and one unit's solver mapped over the batch on two threads wins.
Batch sizes are rounded up to powers of two (padding repeats the first unit) so a service sees only a
handful of shapes.

A stacked NLP couples its units through the common convergence test, so every unit's own gradient is
checked afterwards and a unit that did not converge is solved again alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from shared.errors import SolverError
from shared.sensor_model import FloatArray

#: Ipopt converged, or stopped at round-off with a step too small to matter (we then check the gradient).
_CONVERGED = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small"}


#: Largest batch (parameters x units) built as one stacked NLP; larger ones map a one-unit solver.
_SX_LIMIT = 50_000


def _bucket(n: int) -> int:
    size = 1
    while size < n:
        size *= 2
    return size


@dataclass(frozen=True)
class StackedSolution:
    theta: FloatArray  # (B, n_theta)
    converged: np.ndarray  # (B,) bool, per-unit gradient test
    status: str
    iterations: int


class StackedSolver:
    """Solve ``min_theta f(theta, p)`` for many ``p`` at once with Ipopt."""

    def __init__(self, objective: ca.Function, *, tol: float = 1e-10, grad_tol: float = 1e-7,
                 max_batch: int = 128, max_iter: int = 200) -> None:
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
        self._mapped: set[int] = set()

    def _solver(self, batch: int) -> ca.Function:
        if batch not in self._solvers:
            opts: dict[str, Any] = {
                "print_time": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.tol": self._tol,
                "ipopt.max_iter": self._max_iter,
            }
            try:
                if self.n_param * batch <= _SX_LIMIT:
                    X = ca.SX.sym("X", self.n_theta, batch)
                    P = ca.SX.sym("P", self.n_param, batch)
                    f = ca.sum2(self._f.map(batch)(X, P))
                    self._solvers[batch] = ca.nlpsol(f"stacked{batch}", "ipopt",
                                                     {"x": ca.vec(X), "p": ca.vec(P), "f": f}, opts)
                else:
                    # A stacked NLP this large is slow to build (18 s at 128 x 416 poses as SX) or slow to
                    # solve (as MX); one unit's solver mapped over the batch on two threads is faster here.
                    theta = ca.SX.sym("theta", self.n_theta)
                    p = ca.SX.sym("p", self.n_param)
                    one = ca.nlpsol("unit", "ipopt", {"x": theta, "p": p, "f": self._f(theta, p)}, opts)
                    self._solvers[batch] = one.map(batch, "thread", 2)
                    self._mapped.add(batch)
            except RuntimeError as exc:
                raise SolverError(f"could not build the Ipopt solver for a batch of {batch}: {exc}") from exc
        return self._solvers[batch]

    def warm(self, batch: int) -> None:
        """Build the solver for this batch size now (start-up), not on the first job."""
        self._solver(_bucket(min(batch, self._max_batch)))

    def solve(self, theta0: FloatArray, params: FloatArray) -> StackedSolution:
        """Solve every row of ``params`` starting from the matching row of ``theta0``."""
        theta0 = np.atleast_2d(np.asarray(theta0, dtype=float))
        params = np.atleast_2d(np.asarray(params, dtype=float))
        n = theta0.shape[0]
        thetas, oks, statuses, iters = [], [], [], 0
        for start in range(0, n, self._max_batch):
            part = self._solve_chunk(theta0[start:start + self._max_batch], params[start:start + self._max_batch])
            thetas.append(part.theta)
            oks.append(part.converged)
            statuses.append(part.status)
            iters = max(iters, part.iterations)
        status = statuses[0] if len(set(statuses)) == 1 else ",".join(sorted(set(statuses)))
        return StackedSolution(np.vstack(thetas), np.concatenate(oks), status, iters)

    def _run(self, theta0: FloatArray, params: FloatArray) -> tuple[FloatArray, str, int]:
        n = theta0.shape[0]
        batch = _bucket(n)
        pad = batch - n
        if pad:
            theta0 = np.vstack([theta0, np.repeat(theta0[:1], pad, axis=0)])
            params = np.vstack([params, np.repeat(params[:1], pad, axis=0)])
        solver = self._solver(batch)
        mapped = batch in self._mapped
        try:
            sol = solver(x0=theta0.T, p=params.T) if mapped else solver(x0=theta0.ravel(), p=params.ravel())
        except RuntimeError as exc:
            raise SolverError(f"Ipopt failed on a batch of {n}: {exc}") from exc
        if mapped:  # per-unit statuses are not returned through a map: the gradient test decides
            theta = np.asarray(sol["x"], dtype=float).T[:n]
            return theta, "Solve_Succeeded", -1
        stats = solver.stats()
        theta = np.asarray(sol["x"], dtype=float).reshape(batch, self.n_theta)[:n]
        return theta, str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))

    def _gradient_ok(self, theta: FloatArray, params: FloatArray) -> np.ndarray:
        g = np.asarray(self._grad.map(theta.shape[0])(theta.T, params.T), dtype=float)
        return np.asarray(np.all(np.isfinite(theta), axis=1) & (np.max(np.abs(g), axis=0) <= self._grad_tol))

    def _solve_chunk(self, theta0: FloatArray, params: FloatArray) -> StackedSolution:
        theta, status, iters = self._run(theta0, params)
        ok = self._gradient_ok(theta, params) & (status in _CONVERGED)
        # Units the shared run did not bring to a stationary point get a run of their own.
        for j in np.flatnonzero(~ok):
            t1, s1, i1 = self._run(theta0[j:j + 1], params[j:j + 1])
            theta[j] = t1[0]
            ok[j] = bool(self._gradient_ok(t1, params[j:j + 1])[0]) and s1 in _CONVERGED
            iters = max(iters, i1)
        return StackedSolution(theta, ok, status, iters)
