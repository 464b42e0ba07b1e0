"""Framed binary IMU output: ``A5 5A | u32 seq | 9 x i16 | CRC-16/CCITT (u16)``, little-endian.

The CRC covers the 22 payload bytes (``binascii.crc_hqx``, initial value 0xFFFF). A frame with a bad
CRC is counted and the decoder resynchronises on the next header. The 32-bit counter is unwrapped; a gap
in it is a lost sample, counted and left in ``seq``. Between frames the device may send a reply to a
command, a printable ASCII line ``$...\n``: the decoder takes it out whole (however the reads split it)
and does not count it as skipped bytes; a ``$`` inside a frame is payload.
"""

from __future__ import annotations

import binascii
import struct
from typing import Literal

from pydantic import Field

from shared.frozen import Frozen
from stations.imu.base import (
    MAX_REPLY_BYTES,
    REPLY_START,
    AdapterStats,
    RawBlock,
    ReplyStore,
    SeqUnwrapper,
    is_reply_text,
)
from stations.imu.port import SerialImu

HEADER = b"\xa5\x5a"
PAYLOAD = struct.Struct("<I9h")
FRAME_BYTES = len(HEADER) + PAYLOAD.size + 2


class FrameFormat(Frozen):
    kind: Literal["framed"] = "framed"
    rate_hz: float = Field(default=256.0, gt=0)
    baudrate: int = 921600

    @property
    def has_counter(self) -> bool:
        """Every frame carries the device's 32-bit sample counter."""
        return True


def crc16(data: bytes) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(seq: int, values: list[int] | tuple[int, ...]) -> bytes:
    payload = PAYLOAD.pack(seq & 0xFFFFFFFF, *values)
    return HEADER + payload + struct.pack("<H", crc16(payload))


def _reply_end(buf: bytearray, i: int) -> int:
    """At a ``$`` at ``i``: the index just after the reply line's ``\n``; 0 while the bytes so far may still
    become a reply (wait for more); -1 if they cannot be one."""
    n = len(buf)
    limit = min(n, i + MAX_REPLY_BYTES)
    nl = buf.find(b"\n", i, limit)
    if not is_reply_text(buf[i:nl if nl >= 0 else limit]):
        return -1
    if nl >= 0:
        return nl + 1
    return 0 if limit == n else -1


def _next_candidate(buf: bytearray, start: int) -> int:
    """Where skipping stops: the next header or ``$`` from ``start`` (a last byte that may begin a header stays)."""
    found = [j for j in (buf.find(HEADER, start), buf.find(b"$", start)) if j >= 0]
    if found:
        return min(found)
    n = len(buf)
    return n - 1 if n > start and buf[n - 1] == HEADER[0] else max(start, n)


class FrameDecoder:
    """Feed bytes, get samples; keeps a partial frame (or reply) between calls; replies go to ``replies``.
    No I/O."""

    def __init__(self, replies: ReplyStore | None = None) -> None:
        self._buffer = bytearray()
        self.bad_crc = 0
        self.resyncs = 0  # runs of bytes skipped to find the next header
        self.replies = replies if replies is not None else ReplyStore()
        self._skipping = False  # inside a run of skipped bytes: one resync however long it is

    def feed(self, data: bytes) -> tuple[list[int], list[tuple[int, ...]]]:
        buf = self._buffer
        buf.extend(data)
        seqs: list[int] = []
        rows: list[tuple[int, ...]] = []
        i = 0
        n = len(buf)
        while i < n:
            if buf[i] == REPLY_START:
                end = _reply_end(buf, i)
                if end > 0:
                    self.replies.add(bytes(buf[i:end]))
                    self._skipping = False
                    i = end
                    continue
                if end == 0:
                    break  # the rest of the reply comes with the next read
            elif buf[i] == HEADER[0] and (i + 1 == n or buf[i + 1] == HEADER[1]):
                if n - i < FRAME_BYTES:
                    break  # a partial frame: wait for the rest
                payload = bytes(buf[i + 2:i + 2 + PAYLOAD.size])
                (crc,) = struct.unpack_from("<H", buf, i + 2 + PAYLOAD.size)
                self._skipping = False
                if crc != crc16(payload):
                    self.bad_crc += 1
                    i += 1  # resynchronise: the next header may start inside this frame
                    continue
                seq, *values = PAYLOAD.unpack(payload)
                seqs.append(seq)
                rows.append(tuple(values))
                i += FRAME_BYTES
                continue
            if not self._skipping:
                self.resyncs += 1
                self._skipping = True
            i = _next_candidate(buf, i + 1)
        del buf[:i]
        return seqs, rows


#: Width of the frame's sample counter.
SEQ_BITS = 32


class FrameStream:
    """Frames to samples with unwrapped sequence numbers and statistics. No I/O."""

    def __init__(self, stats: AdapterStats | None = None, replies: ReplyStore | None = None) -> None:
        self.stats = stats or AdapterStats()
        self._decoder = FrameDecoder(replies)
        self.replies = self._decoder.replies
        self._counter = SeqUnwrapper(SEQ_BITS, self.stats)

    def feed(self, data: bytes) -> RawBlock:
        counters, frames = self._decoder.feed(data)
        self.stats.checksum_errors = self._decoder.bad_crc
        self.stats.garbage = self._decoder.resyncs
        seqs: list[int] = []
        rows: list[tuple[int, ...]] = []
        for counter, values in zip(counters, frames, strict=True):
            seq = self._counter.unwrap(counter)
            if seq is not None:
                seqs.append(seq)
                rows.append(values)
        self.stats.samples += len(rows)
        return RawBlock.of(seqs, rows)


class FramedImu(SerialImu):
    """An IMU that sends binary frames over a serial port, and answers commands with ``$`` lines between them."""

    def __init__(self, port: str, fmt: FrameFormat, timeout_s: float = 0.02) -> None:
        super().__init__(port, FrameStream(), fmt.rate_hz, fmt.baudrate, timeout_s)
