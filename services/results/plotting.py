"""The results service's plots: drawn after a record is acknowledged, by a pool of worker processes, from the
unit's stored files.

    store --> queue(path) --> [paths] --> plotter thread --> process pool: ``draw_plots`` (PNG files, the page)

A unit folder waiting for its plots holds a ``.plots-pending`` mark until they are written, so plots a stop
interrupted are found by a rescan of the marks at the next start, and so are those that overflowed the
queue. Plots that a full disk refused keep their mark too: they are tried again every ``retry_s`` and as
soon as a record is stored (space is back then), never given up; only a plot that fails for another reason
(a dataset it cannot draw) is given up, the record staying without it.

The workers end with the service, however it ends: each watches its parent's end of the pipe it was started
through, which closes only when the parent process is gone (a ``kill -9`` runs no clean-up that could stop
the pool).
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import queue
import threading
import time
from collections import Counter
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import suppress
from pathlib import Path

from services.results.store import ResultStore, draw_plots, is_transient
from services.results.unit_folder import UnitFolder

log = logging.getLogger("linecal.results")


def _watch_parent() -> None:
    """Run in each plot worker as it starts: end the worker as soon as the service's process is gone. (Not
    ``prctl(PR_SET_PDEATHSIG)``: that fires when the *thread* that started the worker ends, which may be any
    thread that submitted a plot.)"""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)  # nobody is left to take a result; no clean-up of the pool's is owed to a dead parent

    threading.Thread(target=watch, name="parent watch", daemon=True).start()


def _plot_worker_pid() -> int:
    """Run in each plot worker at start: imports matplotlib there, says which process it is."""
    import services.results.plots  # noqa: F401

    return os.getpid()


class Plotter:
    """Draws the plots of stored units in ``processes`` worker processes; ``counters`` (the service's) count
    ``plots``, ``units_plotted``, ``plot_errors`` and ``plots_waiting_space``."""

    def __init__(self, store: ResultStore, counters: Counter[str], *, processes: int, queue_size: int,
                 accel_field: float, mag_field: float, retry_s: float) -> None:
        self.store = store
        self.counters = counters
        self._fields = (accel_field, mag_field)
        self.retry_s = retry_s
        self._queue: queue.Queue[Path | None] = queue.Queue(maxsize=queue_size)
        self._rescan = threading.Event()  # the queue overflowed or plots wait for space: look for marks on disk
        self._cv = threading.Condition()
        self._plotting: set[Path] = set()  # queued, or being drawn
        #: Refused by a full disk, tried again at ``_retry_at`` (monotonic) or after the next stored record.
        self._waiting_space: set[Path] = set()
        self._retry_at = 0.0
        self._closing = False
        self.pids: set[int] = set()
        self._slots = threading.BoundedSemaphore(2 * processes)
        # spawn, not fork: the service runs Zenoh's threads
        self._pool = ProcessPoolExecutor(max_workers=processes, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_watch_parent)
        for _ in range(processes):
            self._pool.submit(_plot_worker_pid).add_done_callback(self._note_pid)
        if self.store.pending_plots():
            self._rescan.set()  # plots a stop interrupted
        self.thread = threading.Thread(target=self._loop, name="results plotter", daemon=True)
        self.thread.start()

    def _note_pid(self, fut: Future[int]) -> None:
        with suppress(Exception):
            self.pids.add(fut.result())

    def queue(self, path: Path) -> None:
        """Draw the plots of the unit stored in ``path`` (its mark is on disk)."""
        with self._cv:
            self._plotting.add(path)
            if self._waiting_space:
                self._retry_at = 0.0  # a record was just written: there is space again
        try:
            self._queue.put_nowait(path)
        except queue.Full:  # its mark is on disk: the plotter finds it by a rescan
            with self._cv:
                self._plotting.discard(path)
            self._rescan.set()

    def _loop(self) -> None:
        while True:
            self._retry_due()
            if self._rescan.is_set() and self._queue.empty():
                with self._cv:  # cleared under the lock: ``wait`` sees the rescan or what it found
                    self._rescan.clear()
                    found = [p for p in self.store.pending_plots() if p not in self._plotting]
                    self._plotting.update(found)
                    self._cv.notify_all()  # a rescan that found nothing may be what ``wait`` waits for
                for p in found:
                    if not self._submit(p):
                        return
                continue
            try:
                path = self._queue.get(timeout=self._wait_s())
            except queue.Empty:
                continue
            if path is None or not self._submit(path):
                return

    def _wait_s(self) -> float:
        """How long the loop may wait for the next unit: until a retry is due, at most a second (a plot that
        starts waiting for space meanwhile is timed at the next look)."""
        with self._cv:
            if self._waiting_space:
                return min(1.0, max(0.05, self._retry_at - time.monotonic()))
        return 1.0

    def _retry_due(self) -> None:
        """Plots that wait for space go back to the marks a rescan draws, once their retry is due."""
        with self._cv:
            if self._waiting_space and time.monotonic() >= self._retry_at:
                self._waiting_space.clear()  # with the rescan set under the same lock: ``wait`` sees one or other
                self._rescan.set()

    def _submit(self, path: Path) -> bool:
        self._slots.acquire()
        if self._closing:
            self._slots.release()
            return False
        try:
            fut = self._pool.submit(draw_plots, path, *self._fields, self.store.place)
        except RuntimeError:  # the pool is shut down
            self._slots.release()
            return False
        fut.add_done_callback(lambda f: self._plotted(path, f))
        return True

    def _plotted(self, path: Path, fut: Future[int]) -> None:
        self._slots.release()
        waits = not fut.cancelled() and self._judge(path, fut)
        with self._cv:
            self._plotting.discard(path)
            if waits:
                if not self._waiting_space:
                    self._retry_at = time.monotonic() + self.retry_s
                self._waiting_space.add(path)
            self._cv.notify_all()

    def _judge(self, path: Path, fut: Future[int]) -> bool:
        """Count a finished plot job; True if its plots wait for space on the disk (tried again later)."""
        try:
            self.counters["plots"] += fut.result()
            self.counters["units_plotted"] += 1
            return False
        except Exception as exc:  # a plot is not worth losing anything for: the record is stored
            if is_transient(exc):  # a full disk: the mark stays, drawn once there is space
                self.counters["plots_waiting_space"] += 1
                log.warning("plots of %s wait for space on the results disk (%s); tried again every %g s and after "
                            "the next record is stored", path, exc, self.retry_s)
                return True
            self.counters["plot_errors"] += 1
            log.error("plots of %s failed, the record stays without them: %s", path, exc)
            with suppress(OSError):
                UnitFolder(path).give_up_plots()
            return False

    def wait(self, timeout_s: float, space_ok: bool = False) -> bool:
        """Block until every plot queued so far is drawn or given up (``space_ok``: or waits for space on the
        disk); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            return self._cv.wait_for(
                lambda: not self._plotting and self._queue.empty() and not self._rescan.is_set()
                and (space_ok or not self._waiting_space),
                max(0.0, deadline - time.monotonic()))

    def close(self, stop_s: float) -> None:
        """Wait up to ``stop_s`` for the plots in hand (not those waiting for space), then end the workers; what
        is left is drawn at the next start (its marks)."""
        if not self.wait(stop_s, space_ok=True):
            log.warning("stopping with plots still to draw; they are drawn at the next start")
        elif self._waiting_space:
            log.warning("stopping with plots waiting for space on the results disk; they are drawn at the next "
                        "start")
        self._closing = True
        with suppress(queue.Full):
            self._queue.put_nowait(None)
        self._rescan.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self.thread.join(timeout=10)
