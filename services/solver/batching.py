"""Batching: the runs ready to fit are gathered on one thread into batches across stations (``batch_units``
units, or ``batch_window_s`` after the first came) and fitted together; a batch that fails is fitted run by
run, so that one bad run fails only itself."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

from pydantic import ValidationError

from services.solver.assembler import RunReady
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.fitting import BatchFitter, UnitFit
from shared.errors import DataError
from shared.fileconfig import describe_validation_error
from shared.limits import Limits
from shared.product import Product

log = logging.getLogger("linecal.solver")

#: Hands a fitted run's units over: (run, its fits, its product).
HandOver = Callable[[RunReady, list[UnitFit], Product | None], None]
#: Fails a run: (station, run id, reason, its unit serials).
FailRun = Callable[[str, str, str, list[str]], None]


class Batcher:
    def __init__(self, config: SolverConfig, fitter: BatchFitter, default_product: Product | None,
                 counters: Counters, hand_over: HandOver, fail: FailRun, die: Callable[[str], None]) -> None:
        self.config = config
        self.fitter = fitter
        self.default_product = default_product
        self._counters = counters
        self._hand_over = hand_over
        self._fail = fail
        self._die = die
        self.ready: queue.Queue[RunReady | None] = queue.Queue()
        self.batch_sizes: deque[int] = deque(maxlen=50)  # the latest batches, for the status
        self.thread = threading.Thread(target=self._batches, name="solver batches", daemon=True)
        self.thread.start()

    def _batches(self) -> None:
        try:
            self._batch_loop()
        except BaseException as exc:  # without its batch thread the solver fits nothing: stop, loudly
            log.critical("the solver's batch thread died: %r", exc, exc_info=True)
            self._die(f"the batch thread died: {exc!r}")

    def _batch_loop(self) -> None:
        while True:
            first = self.ready.get()
            if first is None:
                return
            batch = [first]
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
                batch.append(nxt)
            self._fit_batch(batch)
            if stop:
                return

    def _product(self, run: RunReady) -> Product | None:
        """The run's product: the one its station named, else the line's default; None: unrated."""
        if run.started.product is None:
            return self.default_product
        try:
            return Product.model_validate(run.started.product)
        except ValidationError as exc:
            raise DataError(f"the product sent by station {run.started.station} is invalid: "
                            f"{describe_validation_error(exc)}") from exc

    def _fit_batch(self, batch: list[RunReady]) -> None:
        """Fit a batch; if that fails, each run alone, so that one bad run fails only itself."""
        try:
            self._fit(batch)
            return
        except Exception:
            log.exception("fitting a batch of %d run(s) failed%s", len(batch),
                          "; fitting each run alone" if len(batch) > 1 else "")
        if len(batch) > 1:
            self._counters.count("batches_split")
            for run in batch:
                self._fit_batch([run])
            return
        run = batch[0]
        self._fail(run.started.station, run.started.run_id, "internal solver error while fitting the run; see "
                   "the solver log", [d.unit_serial for d in run.datasets])

    def _fit(self, batch: list[RunReady]) -> None:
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
            return
        datasets = [d for run in batch for d in run.datasets]
        limits = [p.limits() if p is not None else Limits() for run, p in zip(batch, products, strict=True)
                  for _ in run.datasets]
        t0 = time.monotonic()
        fits = self.fitter.fit(datasets, limits)
        self.batch_sizes.append(len(datasets))
        self._counters.count("batches")
        self._counters.count("units_fitted", len(fits))
        log.info("fitted %d unit(s) from %d run(s) in %.3f s", len(fits), len(batch), time.monotonic() - t0)
        i = 0
        for run, product in zip(batch, products, strict=True):
            mine: list[UnitFit] = fits[i:i + len(run.datasets)]
            i += len(run.datasets)
            self._hand_over(run, mine, product)

    def close(self) -> None:
        self.ready.put(None)
        self.thread.join(timeout=30)
