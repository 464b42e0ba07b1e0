"""One thread per IMU slot: reads the adapter continuously and publishes the run's samples in blocks.

The reader also keeps running statistics of the raw channels since the last mark (count, mean, sum of
squared deviations), so the agent can tell whether a unit was still during a segment without holding
its samples.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field

import numpy as np

from shared.errors import LinecalError
from shared.wire.samples import SampleBlockHeader
from stations.clock import Clock
from stations.imu.base import N_VALUES, ImuSource

log = logging.getLogger("linecal.station")

#: Pause of the reader between reads of the device (real seconds).
_POLL_S = 0.002
#: How soon a wait for the first sample notices a stop or a failed device (real seconds).
_STOP_SLICE_S = 0.02

BlockSink = Callable[[SampleBlockHeader, np.ndarray, np.ndarray], None]


@dataclass(frozen=True)
class SegmentStats:
    """The raw samples of one segment, per channel (ax ay az gx gy gz mx my mz): count, mean and standard
    deviation about the mean (raw counts; 0 with fewer than two samples)."""

    count: int
    mean: np.ndarray
    sd: np.ndarray


@dataclass
class RunningStats:
    """Welford's running mean and M2, merged a block at a time (Chan et al.), for the nine channels."""

    count: int = 0
    mean: np.ndarray = field(default_factory=lambda: np.zeros(N_VALUES))
    m2: np.ndarray = field(default_factory=lambda: np.zeros(N_VALUES))

    def add(self, data: np.ndarray) -> None:
        n_b = len(data)
        if n_b == 0:
            return
        x = np.asarray(data, dtype=float)
        mean_b = x.mean(axis=0)
        m2_b = ((x - mean_b) ** 2).sum(axis=0)
        n = self.count + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / n)
        self.m2 = self.m2 + m2_b + delta**2 * (self.count * n_b / n)
        self.count = n

    def snapshot(self) -> SegmentStats:
        sd = np.sqrt(self.m2 / (self.count - 1)) if self.count > 1 else np.zeros(N_VALUES)
        return SegmentStats(self.count, self.mean.copy(), sd)


class SlotReader:
    def __init__(self, station: str, slot: int, source: ImuSource, sink: BlockSink, clock: Clock,
                 block_samples: int, on_error: Callable[[str], None]) -> None:
        self.station = station
        self.slot = slot
        self.source = source
        self._sink = sink
        self._clock = clock
        self._block_samples = block_samples
        self._on_error = on_error
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()  # a replaced source or stop ends the wait of a reader that is down
        self._next_seq = 0
        self._run: tuple[str, str] | None = None  # (run id, unit serial)
        self._blocks = 0
        self._pending_seq: list[np.ndarray] = []
        self._pending_data: list[np.ndarray] = []
        self._pending_n = 0
        self._first_seen = threading.Event()
        self._stats = RunningStats()
        #: Why the device is down (None while it works); set by ``fail``, cleared by ``replace``.
        self.error: str | None = None
        self._released = False  # the port is closed for a calibration writer (``released``)
        self._thread = threading.Thread(target=self._loop, name=f"imu slot {slot}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def wait_first_sample(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Wait up to ``timeout_s`` (real seconds) until the device delivered a sample since it was opened;
        False at once when ``stop`` is set or the device failed."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            # two events cannot be waited on together: look at the stop and the error in short slices
            if self._first_seen.wait(max(0.0, min(remaining, _STOP_SLICE_S))):
                return True
            if remaining <= 0 or self.error is not None or (stop is not None and stop.is_set()):
                return False

    @property
    def seen_sample(self) -> bool:
        """The device delivered a sample since it was (last) opened."""
        return self._first_seen.is_set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            if self.error is not None:
                # down: the agent's supervision opens the device again and hands it over (``replace``)
                self._wake.wait()
                self._wake.clear()
                continue
            self._read_once()
            # pause even when data came: a busy reader would keep mark() from the lock
            self._stop.wait(_POLL_S)

    def fail(self, reason: str) -> None:
        """The device is not usable (``reason`` says why): close it and tell the agent, once per outage."""
        with self._lock:
            if self.error is not None:
                return
            self.error = f"IMU slot {self.slot}: {reason}"
            with suppress(Exception):  # a port that is gone may fail to close as well
                self.source.close()
        log.error("%s", self.error)
        self._on_error(self.error)

    def replace(self, source: ImuSource) -> None:
        """Read ``source`` (the device opened again) from now on; its sequence numbers start afresh."""
        with self._lock:
            self.source = source
            self._stats = RunningStats()
            self._first_seen.clear()
            self.error = None
        self._wake.set()

    @contextmanager
    def released(self, reopen: Callable[[], ImuSource]) -> Iterator[None]:
        """The device's port closed for another program (a calibration writer's command), then opened again
        with ``reopen``; no read in between, and no failure reported for the closing."""
        with self._lock:
            self._released = True
            with suppress(Exception):
                self.source.close()
        try:
            yield
        finally:
            try:
                source = reopen()
            except (LinecalError, OSError) as exc:
                why = f"could not open the port again after the calibration writer: {exc}"
                with self._lock:  # down before the loop may read the closed port again
                    self.error = f"IMU slot {self.slot}: {why}"
                    self._released = False
                log.error("%s", self.error)
                self._on_error(self.error)
                raise LinecalError(f"IMU slot {self.slot}: {why}") from exc
            self.replace(source)
            with self._lock:
                self._released = False

    def _read_once(self) -> bool:
        try:
            return self._read_locked()
        except (LinecalError, OSError) as exc:  # OSError: a port that vanished (EIO), not wrapped by pyserial
            self.fail(str(exc))
            return False

    def _read_locked(self) -> bool:
        with self._lock:
            if self.error is not None or self._released:
                return False
            block = self.source.read_available()
            if len(block) == 0:
                return False
            self._first_seen.set()
            self._next_seq = int(block.seq[-1]) + 1
            self._stats.add(block.data)
            if self._run is None:
                return True  # between runs the device keeps streaming; nothing is published
            self._pending_seq.append(block.seq)
            self._pending_data.append(block.data)
            self._pending_n += len(block)
            if self._pending_n >= self._block_samples:
                self._flush()
            return True

    def _flush(self) -> None:
        if not self._pending_n or self._run is None:
            return
        seq = np.concatenate(self._pending_seq)
        data = np.concatenate(self._pending_data)
        self._pending_seq, self._pending_data, self._pending_n = [], [], 0
        run_id, serial = self._run
        header = SampleBlockHeader(
            station=self.station, run_id=run_id, slot=self.slot, unit_serial=serial, block=self._blocks,
            count=len(seq), rate_hz=self.source.rate_hz,
            t0_s=self._clock.now() - (len(seq) - 1) / self.source.rate_hz,
        )
        self._blocks += 1
        self._sink(header, seq, data)

    def mark(self) -> tuple[int, SegmentStats]:
        """The device sequence number of the next sample, a segment boundary, and the statistics of the
        samples since the previous mark (which start again from here).

        Everything the device has sent so far is read first, so the boundary is now, not the time of the
        reader's last pass.
        """
        self._read_once()
        with self._lock:
            stats = self._stats.snapshot()
            self._stats = RunningStats()
            return self._next_seq, stats

    def begin_run(self, run_id: str, serial: str) -> None:
        with self._lock:
            self._run = (run_id, serial)
            self._blocks = 0
            self._pending_seq, self._pending_data, self._pending_n = [], [], 0

    def end_run(self, publish: bool = True) -> int:
        """Publish what is pending (or, for an aborted run, drop it) and stop publishing; returns the number
        of blocks of the run."""
        with self._lock:
            try:
                if publish:
                    self._flush()
            finally:
                self._run = None
                self._pending_seq, self._pending_data, self._pending_n = [], [], 0
            return self._blocks

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2)
        with self._lock, suppress(Exception):
            self.source.close()
