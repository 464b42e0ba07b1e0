"""IMU adapters: byte vectors for the parsers, and the real adapters on simulated devices."""

from __future__ import annotations

import struct

import pytest

from stations.gimbal import GimbalConfig
from stations.imu.config import open_imu
from stations.imu.framed import FRAME_BYTES, FrameDecoder, FrameFormat, crc16, encode_frame
from stations.imu.line import LineFormat, parse_line
from stations.sim.truth import UnitSpread
from stations.sim.world import SimConfig, SimWorld
from tests.stations.conftest import ManualClock

VALUES = [100, -200, 16384, 5, -6, 7, 300, -400, 500]


def test_line_parser_vectors() -> None:
    fmt = LineFormat()
    assert parse_line(b"S,42,100,-200,16384,5,-6,7,300,-400,500\r", fmt) == (42, VALUES)
    assert parse_line(b"I,firmware 1.2", fmt) is None  # another tag: not a sample, not garbage
    assert parse_line(b"", fmt) is None
    assert parse_line(b"S,42,100,-200", fmt) is False
    assert parse_line(b"S,42,1x0,-200,16384,5,-6,7,300,-400,500", fmt) is False
    assert parse_line(b"\xff\xfe", fmt) is False


def test_line_parser_custom_order_and_delimiter() -> None:
    fmt = LineFormat(delimiter=";", columns=("gx", "gy", "gz", "ax", "ay", "az", "_", "mx", "my", "mz"), tag=None)
    assert parse_line(b"5;-6;7;100;-200;16384;999;300;-400;500", fmt) == (None, VALUES)
    with pytest.raises(ValueError, match="missing"):
        LineFormat(columns=("ax", "ay"))


def test_frame_vectors() -> None:
    frame = encode_frame(7, VALUES)
    assert len(frame) == FRAME_BYTES == 26
    assert frame[:2] == b"\xa5\x5a"
    payload = struct.pack("<I9h", 7, *VALUES)
    assert frame[2:24] == payload
    assert frame[24:] == struct.pack("<H", crc16(payload))
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value


def test_frame_decoder_resyncs_over_garbage_and_bad_crc() -> None:
    good = [encode_frame(i, VALUES) for i in range(4)]
    bad = bytearray(encode_frame(99, VALUES))
    bad[10] ^= 0xFF
    stream = b"noise" + good[0] + bytes(bad) + good[1] + b"\xa5" + good[2] + good[3][:10]
    dec = FrameDecoder()
    seqs, rows = dec.feed(stream[:17])
    more_seqs, more_rows = dec.feed(stream[17:])
    assert seqs + more_seqs == [0, 1, 2]
    assert list((rows + more_rows)[0]) == VALUES
    assert dec.bad_crc >= 1 and dec.resyncs >= 1
    assert dec.feed(good[3][10:])[0] == [3]  # the partial frame completes


@pytest.mark.parametrize("adapter", [LineFormat(), FrameFormat()], ids=["line", "framed"])
def test_garbage_is_counted_and_skipped(adapter: LineFormat | FrameFormat, manual_clock: ManualClock) -> None:
    exact_rate = UnitSpread(rate_error_sd_ppm=0.0)  # 256 samples per simulated second exactly
    world = SimWorld("adapters", SimConfig(garbage_every=50, spread=exact_rate), GimbalConfig(), {0: adapter},
                     manual_clock).register()
    try:
        imu = open_imu("linecalsim://adapters/imu0", adapter)
        imu.read_available()  # the device starts streaming
        seen: list[int] = []
        for _ in range(40):  # 4 s of device time, read every 0.1 s
            manual_clock.advance(0.1)
            seen.extend(imu.read_available().seq.tolist())
        assert len(seen) == 4 * 256
        assert seen == list(range(seen[0], seen[0] + len(seen)))  # no good sample lost
        bad = imu.stats.garbage + imu.stats.checksum_errors
        assert bad >= len(seen) // 50 - 1
        imu.close()
    finally:
        world.unregister()
