"""Device sample counters: unwrapped across their wrap, gaps (dropped samples) counted and left visible in
``seq``. Byte vectors through the pure decoders, and the real adapter on a pty."""

from __future__ import annotations

import threading
import time

import pytest

from stations.imu.base import AdapterStats, SeqUnwrapper
from stations.imu.config import open_imu
from stations.imu.framed import FrameStream, encode_frame
from stations.imu.line import LineDecoder, LineFormat
from stations.sim.pty_server import PtyServer

VALUES = [100, -200, 16384, 5, -6, 7, 300, -400, 500]
CELLS = ",".join(map(str, VALUES))


def lines(*seqs: int) -> bytes:
    return "".join(f"S,{s},{CELLS}\n" for s in seqs).encode()


def test_unwrapper_across_a_16_bit_wrap() -> None:
    stats = AdapterStats()
    u = SeqUnwrapper(16, stats)
    assert [u.unwrap(s) for s in (65534, 65535, 0, 1)] == [65534, 65535, 65536, 65537]
    assert stats.dropped == 0 and stats.gaps == 0
    assert [u.unwrap(s) for s in (5, 1005)] == [65541, 66541]  # gaps of 3 and 999 samples
    assert stats.dropped == 3 + 999 and stats.gaps == 2
    assert u.unwrap(1005) is None and stats.duplicates == 1  # the same sample twice is used once
    assert u.unwrap(21005) == 86541 and stats.counter_resets == 0  # 20,000 lost: less than half the range


def test_a_counter_that_goes_back_is_a_reset_and_a_gap_not_a_jump() -> None:
    stats = AdapterStats()
    u = SeqUnwrapper(16, stats)
    assert [u.unwrap(s) for s in (40000, 40001, 39000)] == [40000, 40001, 40003]
    assert stats.counter_resets == 1 and stats.dropped == 1 and stats.notes


def test_line_counter_wraps_at_65535_and_gaps_are_counted() -> None:
    dec = LineDecoder(LineFormat())
    block = dec.feed(lines(65533, 65534, 65535))
    assert block.seq.tolist() == [65533, 65534, 65535]
    block = dec.feed(lines(0, 1, 4)[:-7])  # the last line arrives in two pieces
    assert block.seq.tolist() == [65536, 65537]
    block = dec.feed(lines(4)[-7:] + lines(5))
    assert block.seq.tolist() == [65540, 65541]  # 2 and 3 were lost: a gap in seq, counted
    assert dec.stats.dropped == 2 and dec.stats.gaps == 1
    assert block.data[0].tolist() == VALUES


def test_a_wider_counter_reduced_to_16_bits_still_counts_gaps_right() -> None:
    dec = LineDecoder(LineFormat())
    assert dec.feed(lines(70000, 70001, 71001)).seq.tolist() == [70000 % 65536 + i for i in (0, 1, 1001)]
    assert dec.stats.dropped == 999


def test_counter_width_is_configurable() -> None:
    dec = LineDecoder(LineFormat(seq_bits=8))
    assert dec.feed(lines(254, 255, 0, 1)).seq.tolist() == [254, 255, 256, 257]
    with pytest.raises(ValueError):
        LineFormat(seq_bits=0)


def test_without_a_counter_a_garbled_sample_line_is_a_lost_sample() -> None:
    fmt = LineFormat(columns=("tag", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"))
    dec = LineDecoder(fmt)
    stream = f"S,{CELLS}\nS,1,2,3\nI,booting\nS,{CELLS}\n".encode()
    assert dec.feed(stream).seq.tolist() == [0, 2]  # the garbled sample leaves a gap, the status line not
    assert dec.stats.dropped == 1 and dec.stats.garbage == 1
    untagged = LineDecoder(LineFormat(columns=fmt.columns[1:], tag=None))
    assert untagged.feed(f"{CELLS}\n1,2\n{CELLS}\n".encode()).seq.tolist() == [0, 2]


def test_framed_counter_wraps_at_32_bits_and_gaps_are_counted() -> None:
    stream = FrameStream()
    frames = b"".join(encode_frame(s, VALUES) for s in (2**32 - 2, 2**32 - 1, 0, 3))
    block = stream.feed(frames[:40])
    block2 = stream.feed(frames[40:])
    assert block.seq.tolist() + block2.seq.tolist() == [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 3]
    assert stream.stats.dropped == 2 and stream.stats.gaps == 1 and stream.stats.samples == 4


class _Script:
    """A device that sends prepared bytes once, after the port was opened (an adapter clears what was
    waiting before it opened the port, so bytes sent earlier could be lost)."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.opened = threading.Event()

    def write(self, data: bytes) -> None:
        pass

    def read_available(self) -> bytes:
        if not self.opened.is_set():
            return b""
        out, self.data = self.data, b""
        return out


def test_the_line_adapter_on_a_port_unwraps_and_counts() -> None:
    script = _Script(lines(65534, 65535, 0, 2))
    with PtyServer(script) as pty:
        imu = open_imu(pty.path, LineFormat())
        script.opened.set()
        seen: list[int] = []
        deadline = time.monotonic() + 10
        while len(seen) < 4 and time.monotonic() < deadline:
            seen += imu.read_available().seq.tolist()
        imu.close()
    assert seen == [65534, 65535, 65536, 65538]
    assert imu.stats.dropped == 1 and imu.stats.gaps == 1 and imu.stats.samples == 4
