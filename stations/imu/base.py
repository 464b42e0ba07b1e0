"""The IMU source protocol, the block of raw samples it yields, and the device counter's unwrapping."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

N_VALUES = 9  # ax ay az gx gy gz mx my mz


@dataclass(frozen=True)
class RawBlock:
    seq: np.ndarray  # (n,) int64, the device's sample counter, unwrapped: a gap means samples were lost
    data: np.ndarray  # (n, 9) int64 raw counts

    @staticmethod
    def empty() -> RawBlock:
        return RawBlock(np.zeros(0, dtype=np.int64), np.zeros((0, N_VALUES), dtype=np.int64))

    @staticmethod
    def of(seqs: list[int], rows: list[list[int]] | list[tuple[int, ...]]) -> RawBlock:
        if not seqs:
            return RawBlock.empty()
        return RawBlock(np.asarray(seqs, dtype=np.int64), np.asarray(rows, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.seq.shape[0])


@dataclass
class AdapterStats:
    samples: int = 0
    garbage: int = 0  # lines or frames that could not be parsed, skipped
    checksum_errors: int = 0
    #: Samples missing from the stream: gaps in the device counter (without a counter, garbled sample lines).
    dropped: int = 0
    #: Places where samples went missing (one gap may lose many samples).
    gaps: int = 0
    #: Samples whose counter repeated the previous one: used once.
    duplicates: int = 0
    #: Times the counter went back (the device restarted): counted as a gap of at least one sample.
    counter_resets: int = 0
    notes: list[str] = field(default_factory=list)

    def note(self, text: str, keep: int = 5) -> None:
        if len(self.notes) < keep:
            self.notes.append(text)


class SeqUnwrapper:
    """A device counter of ``bits`` bits into a sequence that only grows; pure, no I/O.

    A step forward of more than one is a gap (the samples between were lost): it stays in the sequence,
    so the solver sees it, and is counted. A step back of more than half the counter's range cannot be a
    wrap: the device restarted; the sequence moves on by two (at least one sample lost) and it is counted.
    A counter wider than ``bits`` works too (it is taken modulo ``2**bits``), as long as no gap is longer
    than half of that range.
    """

    def __init__(self, bits: int, stats: AdapterStats) -> None:
        self.modulus = 1 << bits
        self.stats = stats
        self._raw: int | None = None
        self._value = -1

    def unwrap(self, counter: int) -> int | None:
        """The sequence number of a sample with this counter value; None for a repeated sample (skip it)."""
        raw = counter % self.modulus
        if self._raw is None:
            self._raw, self._value = raw, raw
            return raw
        step = (raw - self._raw) % self.modulus
        self._raw = raw
        if step == 0:
            self.stats.duplicates += 1
            return None
        if step > self.modulus // 2:
            self.stats.counter_resets += 1
            self.stats.note(f"sample counter went back to {counter}; the device restarted (or its counter has fewer "
                            f"bits than the {self.modulus.bit_length() - 1} configured)")
            step = 2
        if step > 1:
            self.stats.gaps += 1
            self.stats.dropped += step - 1
        self._value += step
        return self._value

    def next(self) -> int:
        """For a device without a counter: the next sample's sequence number."""
        self._value += 1
        return self._value

    def lost(self, n: int = 1) -> None:
        """For a device without a counter: ``n`` samples are known to be lost (a garbled sample line)."""
        self._value += n
        self.stats.gaps += 1
        self.stats.dropped += n


class ImuSource(Protocol):
    rate_hz: float
    stats: AdapterStats

    def read_available(self) -> RawBlock:
        """Every sample that has arrived so far, without waiting (empty when none)."""
        ...

    def close(self) -> None: ...
