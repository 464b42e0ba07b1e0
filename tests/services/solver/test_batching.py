"""The batch thread: solvers built for a run's shape when it starts, every station told its fit before
any run's files are made, and batches that take what waits."""

from __future__ import annotations

import threading
from collections.abc import Callable

import pytest

from services.calibration._stacked import StackedSolver
from services.calibration.field import field_objective, pose_bucket
from services.solver.assembler import RunReady
from services.solver.batching import Batcher
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.fitting import BatchFitter, FitSettings, UnitFit
from shared.product import Product
from shared.sensor_model import GainModel
from tests.services.solver.test_still_windows_as_poses import _dataset


def test_a_stacked_solver_warmed_for_a_batch_builds_every_shape_a_batch_uses() -> None:
    solver = StackedSolver(field_objective(GainModel.FULL, pose_bucket(9)))
    solver.warm(64)
    assert sorted(solver._solvers) == [1, 2, 4, 8]  # larger batches run in chunks of 8: nothing more to build


def test_a_run_of_a_new_shape_has_its_solvers_built_when_it_starts() -> None:
    fitter = BatchFitter(FitSettings())
    config = SolverConfig(warm_poses=45)
    batcher = Batcher(config, fitter, None, Counters(), lambda *_: lambda: None, lambda *_: None,
                      lambda reason: pytest.fail(reason))
    ready, _ = _dataset(True)
    batcher.prepare(len(ready.datasets[0].accel))
    batcher.prepare(len(ready.datasets[0].accel))  # a second run of the shape asks for nothing more
    batcher.close()  # the batch thread took the request before the close
    for model in {FitSettings().accel_model, FitSettings().mag_model}:
        assert sorted(fitter.field.solver(model, 3)._solvers) == [1, 2, 4, 8]
    assert fitter.field.solver(GainModel.FULL, 45)._solvers == {}  # warm_poses: the service's own, built there


def test_every_run_of_a_batch_hears_its_fit_before_any_files_are_made(
        fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    order: list[str] = []
    done = threading.Event()

    def hand_over(run: RunReady, fits: list[UnitFit], product: Product | None) -> Callable[[], None]:
        order.append(f"told {run.started.run_id}")

        def file() -> None:
            order.append(f"filed {run.started.run_id}")
            if len(order) == 4:
                done.set()
        return file

    first, _ = _dataset(True)
    second = RunReady(first.started.model_copy(update={"run_id": "r2"}), first.completed, first.datasets, 0.0)
    batcher = Batcher(SolverConfig(batch_window_s=5.0, batch_units=2), fitter_for(FitSettings()), None, Counters(),
                      hand_over, lambda *_: None, lambda reason: pytest.fail(reason))
    batcher.ready.put(first)
    batcher.ready.put(second)
    assert done.wait(60), order
    batcher.close()
    assert order == ["told r1", "told r2", "filed r1", "filed r2"]


def test_a_run_waiting_for_its_fit_goes_before_the_files_of_the_batch_fitted_before_it(
        fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    order: list[str] = []
    done = threading.Event()
    first, _ = _dataset(True)
    second = RunReady(first.started.model_copy(update={"run_id": "r2"}), first.completed, first.datasets, 0.0)
    batcher: Batcher

    def hand_over(run: RunReady, fits: list[UnitFit], product: Product | None) -> Callable[[], None]:
        order.append(f"told {run.started.run_id}")
        if run is first:  # the next run is complete while the first one's files are still to be made
            batcher.ready.put(second)

        def file() -> None:
            order.append(f"filed {run.started.run_id}")
            if len(order) == 4:
                done.set()
        return file

    batcher = Batcher(SolverConfig(batch_units=1), fitter_for(FitSettings()), None, Counters(), hand_over,
                      lambda *_: None, lambda reason: pytest.fail(reason))
    batcher.ready.put(first)
    assert done.wait(60), order
    batcher.close()
    assert order == ["told r1", "told r2", "filed r1", "filed r2"]


def test_a_solver_stopping_files_the_runs_it_fitted(fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    order: list[str] = []
    first, _ = _dataset(True)
    batcher: Batcher

    def hand_over(run: RunReady, fits: list[UnitFit], product: Product | None) -> Callable[[], None]:
        order.append("told")
        batcher.ready.put(None)  # the stop comes before the files are made
        return lambda: order.append("filed")

    batcher = Batcher(SolverConfig(batch_units=1), fitter_for(FitSettings()), None, Counters(), hand_over,
                      lambda *_: None, lambda reason: pytest.fail(reason))
    batcher.ready.put(first)
    batcher.thread.join(60)
    assert not batcher.thread.is_alive()
    assert order == ["told", "filed"]
