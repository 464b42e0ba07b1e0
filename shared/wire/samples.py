"""Raw sample blocks: a small JSON header and the samples as little-endian binary arrays.

Layout of one block (encoding ``application/x-linecal-samples; v=1``)::

    b"LCS1" | u32 header length | header (JSON, ``SampleBlockHeader``) | seq (count x i64) | data (count x 9 x i32)

``data`` columns are ``ax, ay, az, gx, gy, gz, mx, my, mz`` in raw counts; ``seq`` is the device's own
sample counter, so gaps inside a block are visible. ``block`` numbers the blocks of one slot in one run
from 0, so a receiver detects lost or reordered blocks.
"""

from __future__ import annotations

import struct

import numpy as np
from pydantic import Field, ValidationError

from shared.errors import DataError
from shared.frozen import Frozen

ENCODING = "application/x-linecal-samples; v=1"
MAGIC = b"LCS1"
COLUMNS = ("ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")
_HEAD = struct.Struct("<4sI")


class SampleBlockHeader(Frozen):
    station: str
    run_id: str
    slot: int = Field(ge=0)
    unit_serial: str
    block: int = Field(ge=0)
    count: int = Field(ge=0)
    rate_hz: float = Field(gt=0)
    #: Station clock time of the first sample, seconds.
    t0_s: float


def encode_block(header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> bytes:
    if seq.shape != (header.count,) or data.shape != (header.count, len(COLUMNS)):
        raise ValueError(f"block arrays {seq.shape}, {data.shape} do not match count {header.count}")
    head = header.model_dump_json().encode()
    return b"".join([
        _HEAD.pack(MAGIC, len(head)), head,
        np.ascontiguousarray(seq, dtype="<i8").tobytes(), np.ascontiguousarray(data, dtype="<i4").tobytes(),
    ])


def block_header(payload: bytes) -> tuple[SampleBlockHeader, int]:
    """A block's header, and where its arrays begin, without decoding them; DataError if malformed."""
    if len(payload) < _HEAD.size:
        raise DataError(f"sample block of {len(payload)} bytes is shorter than its {_HEAD.size}-byte prefix")
    magic, n_head = _HEAD.unpack_from(payload)
    if magic != MAGIC:
        raise DataError(f"sample block starts with {magic!r}, expected {MAGIC!r} (format v1)")
    end = _HEAD.size + n_head
    try:
        return SampleBlockHeader.model_validate_json(payload[_HEAD.size:end]), end
    except ValidationError as exc:
        raise DataError(f"sample block header is invalid: {exc.errors()[0]['msg']}") from exc


def decode_block(payload: bytes) -> tuple[SampleBlockHeader, np.ndarray, np.ndarray]:
    """Header, seq (count,) int64 and data (count, 9) int32 (as on the wire: a receiver that keeps blocks
    keeps them at their size); DataError on anything malformed."""
    header, end = block_header(payload)
    n = header.count
    expected = end + n * 8 + n * len(COLUMNS) * 4
    if len(payload) != expected:
        raise DataError(f"sample block holds {len(payload)} bytes, expected {expected} for {n} samples")
    seq = np.frombuffer(payload, dtype="<i8", count=n, offset=end).astype(np.int64)
    data = np.frombuffer(payload, dtype="<i4", count=n * len(COLUMNS), offset=end + n * 8)
    # int32 as on the wire (copied out of the payload): a run's blocks held until it ends take half the
    # memory of int64, and every statistic of them is taken in float64 or an int64 accumulator anyway
    return header, seq, data.reshape(n, len(COLUMNS)).astype(np.int32)
