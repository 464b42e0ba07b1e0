"""Batching: the runs ready to fit are gathered on one thread into batches across stations (``batch_units``
units, or ``batch_window_s`` after the first came) and fitted together; a batch that fails is fitted run by
run, so that one bad run fails only itself. Each station hears its fit as soon as its batch is fitted; the
runs' files (the datasets' CSVs) are made once no other run waits for its fit.

A run's start says how many static poses its datasets will have (``prepare``): the solvers for a shape not
seen yet are built on the same thread while the run is measured, a minute or more before its data are
complete, so that no build lands between a run's end and its fit (a station waits for that, gimbal still)."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import ValidationError

from services.solver.assembler import RunReady
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.fitting import BatchFitter, UnitFit
from shared.errors import DataError
from shared.fileconfig import describe_validation_error
from shared.limits import Limits
from shared.memory import give_back_memory
from shared.product import Product

log = logging.getLogger("linecal.solver")

#: Hands a fitted run's units over: (run, its fits, its product); tells its station at once and returns what
#: files its records, run once no other run waits for its fit.
HandOver = Callable[[RunReady, list[UnitFit], Product | None], Callable[[], None]]
#: A run told its fit, and what files its records.
_Filing = tuple[RunReady, Callable[[], None]]
#: Fails a run: (station, run id, reason, its unit serials).
FailRun = Callable[[str, str, str, list[str]], None]


@dataclass(frozen=True)
class _Warm:
    """Build the solvers for runs of ``n_poses`` static poses (one of them has started)."""

    n_poses: int


class Batcher:
    def __init__(self, config: SolverConfig, fitter: BatchFitter, default_product: Product | None,
                 counters: Counters, hand_over: HandOver, fail: FailRun, die: Callable[[str], None],
                 on_fitted: Callable[[float], None] | None = None) -> None:
        """``on_fitted``: told how long each batch's fit took (s), for the metrics."""
        self.config = config
        self._on_fitted = on_fitted
        self.fitter = fitter
        self.default_product = default_product
        self._counters = counters
        self._hand_over = hand_over
        self._fail = fail
        self._die = die
        self.ready: queue.Queue[RunReady | _Warm | None] = queue.Queue()
        self._prepared = {config.warm_poses}  # the shapes built or on their way (the service warms this one)
        self._prepared_lock = threading.Lock()
        self.batch_sizes: deque[int] = deque(maxlen=50)  # the latest batches, for the status
        self.thread = threading.Thread(target=self._batches, name="solver batches", daemon=True)
        self.thread.start()

    def prepare(self, n_poses: int) -> None:
        """A run with ``n_poses`` static poses has started: have its solvers built before its data are in."""
        with self._prepared_lock:
            if n_poses in self._prepared:
                return
            self._prepared.add(n_poses)
        self.ready.put(_Warm(n_poses))

    def _warm(self, item: _Warm) -> None:
        t0 = time.monotonic()
        try:
            self.fitter.warm(item.n_poses, self.config.batch_units)
        except Exception:  # the run's fit builds them then, or says what is wrong
            log.exception("building the solvers for %d poses failed", item.n_poses)
            return
        log.info("solvers for %d poses built in %.1f s (a run of that shape started)", item.n_poses,
                 time.monotonic() - t0)

    def _batches(self) -> None:
        try:
            self._batch_loop()
        except BaseException as exc:  # without its batch thread the solver fits nothing: stop, loudly
            log.critical("the solver's batch thread died: %r", exc, exc_info=True)
            self._die(f"the batch thread died: {exc!r}")

    def _batch_loop(self) -> None:
        # runs fitted whose files are still to be made: made while no other run waits for its fit, so that
        # a station's wait is the fits before its own, not their files too (40 ms a unit)
        pending: deque[_Filing] = deque()
        while True:
            if pending and self.ready.empty():
                self._file(pending.popleft())
                if not pending and self.ready.empty():  # the line has caught up: freed blocks go back
                    give_back_memory()
                continue
            first = self.ready.get()
            if first is None:
                break
            if isinstance(first, _Warm):
                self._warm(first)
                continue
            batch = [first]
            warms: list[_Warm] = []  # a shape announced while a batch gathers is built after its fit
            deadline = time.monotonic() + self.config.batch_window_s
            stop = False
            while sum(len(r.datasets) for r in batch) < self.config.batch_units:
                try:
                    nxt = self.ready.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                if isinstance(nxt, _Warm):
                    warms.append(nxt)
                else:
                    batch.append(nxt)
            pending.extend(self._fit_batch(batch))
            for w in warms:
                self._warm(w)
            if stop:
                break
            if self.ready.empty() and not pending:  # the line has caught up: freed blocks go back to the system
                give_back_memory()
        while pending:  # stopping: the runs fitted are filed first
            self._file(pending.popleft())

    def _file(self, filing: _Filing) -> None:
        run, file = filing
        try:
            file()
        except Exception:  # that run only: the others are filed
            log.exception("filing run %s of station %s failed", run.started.run_id, run.started.station)
            self._fail(run.started.station, run.started.run_id, "internal solver error while filing the "
                       "run; see the solver log", [d.unit_serial for d in run.datasets])

    def _product(self, run: RunReady) -> Product | None:
        """The run's product: the one its station named, else the line's default; None: unrated."""
        if run.started.product is None:
            return self.default_product
        try:
            return Product.model_validate(run.started.product)
        except ValidationError as exc:
            raise DataError(f"the product sent by station {run.started.station} is invalid: "
                            f"{describe_validation_error(exc)}") from exc

    def _fit_batch(self, batch: list[RunReady]) -> list[_Filing]:
        """Fit a batch and tell each station its fit; if that fails, each run alone, so that one bad run fails
        only itself. What returns makes the runs' files."""
        try:
            return self._fit(batch)
        except Exception:
            log.exception("fitting a batch of %d run(s) failed%s", len(batch),
                          "; fitting each run alone" if len(batch) > 1 else "")
        if len(batch) > 1:
            self._counters.count("batches_split")
            return [filing for run in batch for filing in self._fit_batch([run])]
        run = batch[0]
        self._fail(run.started.station, run.started.run_id, "internal solver error while fitting the run; see "
                   "the solver log", [d.unit_serial for d in run.datasets])
        return []

    def _fit(self, batch: list[RunReady]) -> list[_Filing]:
        products: list[Product | None] = []
        good: list[RunReady] = []
        for run in batch:
            try:
                products.append(self._product(run))
                good.append(run)
            except DataError as exc:  # that run only: the others of the batch are fitted
                self._fail(run.started.station, run.started.run_id, str(exc), [d.unit_serial for d in run.datasets])
        batch = good
        if not batch:
            return []
        datasets = [d for run in batch for d in run.datasets]
        limits = [p.limits() if p is not None else Limits() for run, p in zip(batch, products, strict=True)
                  for _ in run.datasets]
        t0 = time.monotonic()
        fits = self.fitter.fit(datasets, limits)
        self.batch_sizes.append(len(datasets))
        self._counters.count("batches")
        self._counters.count("units_fitted", len(fits))
        fit_s = time.monotonic() - t0
        if self._on_fitted is not None:
            self._on_fitted(fit_s)
        log.info("fitted %d unit(s) from %d run(s) in %.3f s", len(fits), len(batch), fit_s)
        i = 0
        filings: list[_Filing] = []
        for run, product in zip(batch, products, strict=True):
            mine: list[UnitFit] = fits[i:i + len(run.datasets)]
            i += len(run.datasets)
            filings.append((run, self._hand_over(run, mine, product)))
        return filings

    def close(self) -> None:
        self.ready.put(None)
        self.thread.join(timeout=30)
