"""The slot reader's running statistics: per segment, exactly those of the samples between two marks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stations.config import StillnessConfig, load_station
from stations.imu.base import AdapterStats, RawBlock
from stations.reader import RunningStats, SlotReader
from tests.stations.conftest import ManualClock


class QueueSource:
    """An IMU source that yields the blocks a test puts in."""

    rate_hz = 256.0

    def __init__(self) -> None:
        self.stats = AdapterStats()
        self.pending: list[RawBlock] = []
        self.next_seq = 0

    def put(self, data: np.ndarray) -> None:
        seq = np.arange(self.next_seq, self.next_seq + len(data), dtype=np.int64)
        self.next_seq += len(data)
        self.pending.append(RawBlock(seq, np.asarray(data, dtype=np.int64)))

    def read_available(self) -> RawBlock:
        if not self.pending:
            return RawBlock.empty()
        blocks, self.pending = self.pending, []
        return RawBlock(np.concatenate([b.seq for b in blocks]), np.vstack([b.data for b in blocks]))

    def close(self) -> None:
        pass


def test_running_stats_merged_in_blocks_equal_those_of_all_samples() -> None:
    rng = np.random.default_rng(4)
    x = np.rint(rng.normal([100, -5, 16000, 3, -2, 1, 200, 50, -300], [60, 60, 60, 7, 7, 7, 3, 3, 3], (1000, 9)))
    stats = RunningStats()
    i = 0
    for n in (1, 2, 300, 7, 600, 90):
        stats.add(x[i:i + n])
        i += n
    snap = stats.snapshot()
    assert snap.count == 1000
    np.testing.assert_allclose(snap.mean, x.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(snap.sd, x.std(axis=0, ddof=1), rtol=1e-9)
    assert np.all(RunningStats().snapshot().sd == 0)


def test_mark_gives_the_statistics_since_the_previous_mark(manual_clock: ManualClock) -> None:
    src = QueueSource()
    reader = SlotReader("s", 0, src, lambda *a: None, manual_clock, 128, lambda reason: None)
    src.put(np.full((50, 9), 7))
    seq, _ = reader.mark()
    assert seq == 50
    still = np.tile(np.arange(9), (100, 1))
    moving = still.copy()
    moving[:, 3] = np.linspace(-500, 500, 100)
    src.put(still)
    src.put(moving)
    seq, stats = reader.mark()
    assert seq == 250 and stats.count == 200
    assert stats.sd[3] == pytest.approx(np.std(np.concatenate([still[:, 3], moving[:, 3]]), ddof=1))
    assert stats.sd[4] == 0.0
    seq, stats = reader.mark()  # nothing since: a fresh start
    assert seq == 250 and stats.count == 0


def test_stillness_limits_are_read_from_the_station_file(tmp_path: Path) -> None:
    f = tmp_path / "station.toml"
    f.write_text('station = "s1"\n[[slots]]\nslot = 0\nport = "/dev/ttyUSB0"\n'
                 "[stillness]\ngyro_sd_max_counts = 80\n")
    cfg = load_station(f)
    assert cfg.stillness == StillnessConfig(gyro_sd_max_counts=80.0, accel_sd_max_counts=300.0)
    f.write_text('station = "s1"\n[[slots]]\nslot = 0\nport = "/dev/ttyUSB0"\n[stillness]\ngyro_sd = 80\n')
    with pytest.raises(Exception, match="gyro_sd"):
        load_station(f)
