"""Reply lines (``$...\\n``) a device interleaves in its sample stream: the decoders take them out whole,
however the reads split them, and count them neither as samples nor as garbage."""

from __future__ import annotations

import threading

import pytest

from stations.imu.base import REPLIES_KEPT, CommandPort, ReplyStore
from stations.imu.framed import FramedImu, FrameStream, encode_frame
from stations.imu.line import LineDecoder, LineFormat, LineImu

VALUES = [100, -200, 16384, 5, -6, 7, 300, -400, 500]
OK = b"$CAL,OK,12345*1F"


def line(seq: int) -> bytes:
    return b"S," + str(seq).encode() + b"," + b",".join(str(v).encode() for v in VALUES) + b"\n"


def test_a_line_starting_with_dollar_is_a_reply_not_a_sample_nor_garbage() -> None:
    dec = LineDecoder(LineFormat())
    stream = line(0) + OK + b"\r\n" + line(1) + b"$CAL,ERR,bad-checksum*00\n" + line(2)
    block = dec.feed(stream[:25])
    block2 = dec.feed(stream[25:])
    assert block.seq.tolist() + block2.seq.tolist() == [0, 1, 2]
    assert dec.replies.take() == [OK, b"$CAL,ERR,bad-checksum*00"]
    assert dec.replies.take() == []  # taken once
    assert dec.stats.garbage == 0 and dec.stats.dropped == 0
    # the same stream split in the middle of the reply: the reply still comes out whole
    dec = LineDecoder(LineFormat(tag=None, columns=("seq", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")))
    plain = b"0,1,2,3,4,5,6,7,8,9\n" + OK + b"\n" + b"1,1,2,3,4,5,6,7,8,9\n"
    cut = plain.index(b"OK")
    assert dec.feed(plain[:cut]).seq.tolist() == [0]
    assert dec.replies.take() == []
    assert dec.feed(plain[cut:]).seq.tolist() == [1]
    assert dec.replies.take() == [OK] and dec.stats.garbage == 0 and dec.stats.dropped == 0


def test_samples_a_device_tags_with_dollar_stay_samples() -> None:
    """NMEA-style devices start their sample lines with '$' as well: a line that parses as a sample is one."""
    dec = LineDecoder(LineFormat(tag="$IMU"))
    stream = b"".join(b"$IMU," + str(i).encode() + b"," + b",".join(str(v).encode() for v in VALUES) + b"\n"
                      for i in range(3)) + OK + b"\n"
    assert dec.feed(stream).seq.tolist() == [0, 1, 2]
    assert dec.replies.take() == [OK] and dec.stats.garbage == 0


def frames(*seqs: int) -> bytes:
    return b"".join(encode_frame(s, VALUES) for s in seqs)


@pytest.mark.parametrize("cut", [1, 5, len(OK), len(OK) + 1])
def test_a_reply_between_frames_comes_out_whole_however_the_reads_split_it(cut: int) -> None:
    stream = frames(0, 1) + OK + b"\r\n" + frames(2)
    at = len(frames(0, 1)) + cut
    fs = FrameStream()
    first = fs.feed(stream[:at])
    assert fs.replies.take() == []
    second = fs.feed(stream[at:])
    assert first.seq.tolist() + second.seq.tolist() == [0, 1, 2]
    assert fs.replies.take() == [OK]
    assert fs.stats.garbage == 0 and fs.stats.checksum_errors == 0


def test_a_reply_at_the_end_of_a_read_is_not_held_back_for_a_whole_frame() -> None:
    fs = FrameStream()
    fs.feed(frames(0) + b"$OK\n")  # shorter than a frame
    assert fs.replies.take() == [b"$OK"]


def test_a_dollar_inside_a_frame_is_payload() -> None:
    dollar_values = [0x2424, 0x0A24, 100, 36, 10, -6, 7, 300, 0x240A]  # '$' and '\n' bytes in the payload
    stream = encode_frame(0x24240A24, dollar_values) + encode_frame(1, dollar_values)
    fs = FrameStream()
    block = fs.feed(stream)
    assert len(block) == 2 and block.data[0].tolist() == dollar_values
    assert fs.replies.take() == [] and fs.stats.garbage == 0


def test_replies_inside_garbage_are_found_and_garbage_is_one_resync() -> None:
    fs = FrameStream()
    block = fs.feed(b"\x00\xff junk " + OK + b"\n" + frames(0) + b"\x13\x37$\x01not a reply\n" + frames(1))
    assert block.seq.tolist() == [0, 1]
    assert fs.replies.take() == [OK]
    assert fs.stats.garbage == 2  # the junk before the reply, and the run holding a false '$'
    # a '$' run longer than any reply (256 bytes) is garbage, not a reply that never ends
    fs = FrameStream()
    fs.feed(b"$" + b"x" * 300 + b"\n" + frames(0, 1))
    assert fs.replies.take() == [] and fs.stats.garbage == 1 and fs.stats.samples == 2
    fs.feed(b"$" + b"y" * 200 + b"\n" + frames(2))  # a long reply is still one
    assert fs.replies.take() == [b"$" + b"y" * 200] and fs.stats.garbage == 1


def test_a_bad_frame_then_a_reply() -> None:
    bad = bytearray(encode_frame(5, VALUES))
    bad[8] ^= 0x40
    fs = FrameStream()
    block = fs.feed(frames(4) + bytes(bad) + OK + b"\n" + frames(6))
    assert block.seq.tolist() == [4, 6]
    assert fs.replies.take() == [OK]
    assert fs.stats.checksum_errors == 1


def test_the_reply_store_is_bounded_and_thread_safe() -> None:
    store = ReplyStore()
    for i in range(67):
        store.add(b"$%d\r\n" % i)
    lines = store.take()
    assert len(lines) == REPLIES_KEPT == 64 and lines[0] == b"$3" and store.dropped == 3  # the oldest go
    # one thread adds (the reader), another takes (the agent): every line once, in order
    store = ReplyStore(keep=5000)

    def produce() -> None:
        for i in range(4000):
            store.add(b"$%d" % i)

    producer = threading.Thread(target=produce)
    got: list[bytes] = []
    producer.start()
    while producer.is_alive():
        got += store.take()
    producer.join(timeout=10)
    got += store.take()
    assert got == [b"$%d" % i for i in range(4000)] and store.dropped == 0


def test_both_adapters_are_command_ports() -> None:
    assert issubclass(LineImu, CommandPort) and issubclass(FramedImu, CommandPort)
