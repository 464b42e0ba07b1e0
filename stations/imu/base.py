"""The IMU source protocol, the block of raw samples it yields, the device counter's unwrapping, and the
command side of a device: what the station sends it and the reply lines it interleaves in its stream."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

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


#: A reply line from the device starts with this byte (NMEA style) and ends with ``\n``.
REPLY_START = ord("$")
#: Reply lines kept until someone takes them; older ones are dropped (nobody asked for them).
REPLIES_KEPT = 64
#: A reply longer than this is not one (the bytes are garbage, or a frame that happens to hold a ``$``).
MAX_REPLY_BYTES = 256


@runtime_checkable
class CommandPort(Protocol):
    """A device the station can send commands to and read the answers of (see ``stations/writer.py``)."""

    def send(self, data: bytes) -> None:
        """Write ``data`` to the device's port."""
        ...

    def take_replies(self) -> list[bytes]:
        """The reply lines received since the last call, oldest first, each without its line ending."""
        ...


class ReplyStore:
    """The reply lines a decoder found, bounded and thread-safe: the reader thread adds, the agent's takes."""

    def __init__(self, keep: int = REPLIES_KEPT) -> None:
        self._lines: deque[bytes] = deque(maxlen=keep)
        self._lock = threading.Lock()
        #: Replies dropped because ``keep`` newer ones came before anyone took them.
        self.dropped = 0

    def add(self, line: bytes) -> None:
        with self._lock:
            if len(self._lines) == self._lines.maxlen:
                self.dropped += 1
            self._lines.append(line.rstrip(b"\r\n"))

    def take(self) -> list[bytes]:
        with self._lock:
            lines = list(self._lines)
            self._lines.clear()
            return lines


def is_reply_text(data: bytes | bytearray) -> bool:
    """Every byte printable ASCII (a ``\r`` allowed at the end): what a reply line is made of."""
    body = data[:-1] if data[-1:] == b"\r" else data
    return all(0x20 <= c <= 0x7E for c in body)
