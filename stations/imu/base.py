"""The IMU source protocol and the block of raw samples it yields."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

N_VALUES = 9  # ax ay az gx gy gz mx my mz


@dataclass(frozen=True)
class RawBlock:
    seq: np.ndarray  # (n,) int64, the device's sample counter
    data: np.ndarray  # (n, 9) int64 raw counts

    @staticmethod
    def empty() -> RawBlock:
        return RawBlock(np.zeros(0, dtype=np.int64), np.zeros((0, N_VALUES), dtype=np.int64))

    def __len__(self) -> int:
        return int(self.seq.shape[0])


@dataclass
class AdapterStats:
    samples: int = 0
    garbage: int = 0  # lines or frames that could not be parsed, skipped
    checksum_errors: int = 0
    notes: list[str] = field(default_factory=list)

    def note(self, text: str, keep: int = 5) -> None:
        if len(self.notes) < keep:
            self.notes.append(text)


class ImuSource(Protocol):
    rate_hz: float
    stats: AdapterStats

    def read_available(self) -> RawBlock:
        """Every sample that has arrived so far, without waiting (empty when none)."""
        ...

    def close(self) -> None: ...
