"""The byte format of a retained run on disk (``stations.retention_disk`` does the I/O): one file per run,
written append-only, so that a station killed mid-write leaves at most a torn last record, which its
framing shows.

    file    = preamble record*
    preamble: b"LCRT" | u16 format version (1) | u16 0                       8 bytes
    record  : u32 payload length | u8 kind | payload | u32 CRC-32 of the 5 bytes before and the payload

Integers are big-endian. The first record is the ``HEADER`` (JSON: station, run id, order); ``MESSAGE``
kinds hold what the station published for the run, in order, and the rest what the station knows of the
run besides (the solver's ``fitted`` report, the station's own word). A decoder reads records until the
first one that is cut short or does not match its CRC: what follows it is a torn tail.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from shared.errors import DataError

MAGIC = b"LCRT"
FORMAT_VERSION = 1
_PREAMBLE = struct.Struct(">4sHH")
_FRAME = struct.Struct(">IB")
_CRC = struct.Struct(">I")
PREAMBLE_BYTES = _PREAMBLE.size
#: The largest payload a record may claim: past it a length is damage, not a message (a sample block of 65,536
#: samples is 5 MiB).
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024


class RecordKind(IntEnum):
    HEADER = 0  # JSON {"station", "run_id", "order"}: whose run it is, and its place among the station's runs
    SAMPLES = 1  # a published sample block
    EVENT = 2  # a published event of the run in progress
    EVENT_VERIFY_NEXT = 3  # the routine's end (``RunCompleted``), with the verification phase to follow
    EVENT_END = 4  # the run's last event (``RunCompleted`` without verification, ``RunAborted``, ``RunVerified``)
    REPORT = 5  # the solver's ``fitted`` report on the run (JSON): a verification taken up after a restart needs it
    NOTE = 6  # the station's own word on the run (JSON {"state", "reason"}), e.g. that it gave the run up


#: The kinds that are messages the station published (and replays, in order).
MESSAGE_KINDS = frozenset({RecordKind.SAMPLES, RecordKind.EVENT, RecordKind.EVENT_VERIFY_NEXT, RecordKind.EVENT_END})


def encode_preamble(version: int = FORMAT_VERSION) -> bytes:
    return _PREAMBLE.pack(MAGIC, version, 0)


def encode_record(kind: RecordKind, payload: bytes) -> bytes:
    """One framed record."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DataError(f"a retained message of {len(payload)} bytes is over the {MAX_PAYLOAD_BYTES} a record holds")
    frame = _FRAME.pack(len(payload), int(kind))
    return frame + payload + _CRC.pack(zlib.crc32(payload, zlib.crc32(frame)))


def encode_header(station: str, run_id: str, order: int) -> bytes:
    """The preamble and the header record: a new run file's first bytes."""
    meta = json.dumps({"station": station, "run_id": run_id, "order": order}, sort_keys=True).encode()
    return encode_preamble() + encode_record(RecordKind.HEADER, meta)


@dataclass(frozen=True)
class Header:
    station: str
    run_id: str
    order: int


@dataclass
class Decoded:
    """What a run file holds: its header, its whole records after it (kind, payload) in order, and where the
    last whole record ends (``end``); ``torn`` says why the bytes after ``end`` are no record ("" if none)."""

    header: Header | None
    records: list[tuple[RecordKind, bytes]] = field(default_factory=list)
    end: int = 0
    torn: str = ""


def check_preamble(data: bytes, where: str) -> None:
    """``DataError`` unless ``data`` starts with a preamble of this format's version."""
    magic, version, _ = _PREAMBLE.unpack_from(data)
    if magic != MAGIC:
        raise DataError(f"{where} is not a linecal retention file (it starts {data[:4]!r}, not {MAGIC!r}); move it "
                        "out of the station's retention folder")
    if version != FORMAT_VERSION:
        raise DataError(f"{where} is in retention format version {version}; this linecal reads version "
                        f"{FORMAT_VERSION}. Run the linecal that wrote it until its runs are filed, or move the file "
                        "out of the station's retention folder (its run can then not be fetched again)")


def _header(payload: bytes, where: str) -> Header:
    try:
        meta: Any = json.loads(payload)
        return Header(station=str(meta["station"]), run_id=str(meta["run_id"]), order=int(meta["order"]))
    except (ValueError, TypeError, KeyError) as exc:
        raise DataError(f"{where}: its header record is not a run's header ({exc!r}); move the file out of the "
                        "station's retention folder") from exc


def decode_file(data: bytes, where: str = "retention file") -> Decoded:
    """Every whole record of a run file. ``DataError`` for a file of another format or version (never cut:
    it is no torn file of ours); a file cut short or damaged has its torn tail named, not raised."""
    if len(data) < PREAMBLE_BYTES:
        return Decoded(None, torn=f"{len(data)} bytes, shorter than the {PREAMBLE_BYTES}-byte preamble")
    check_preamble(data, where)
    out = Decoded(None, end=PREAMBLE_BYTES)
    pos = PREAMBLE_BYTES
    while pos < len(data):
        if pos + _FRAME.size > len(data):
            out.torn = f"a record's frame cut short at byte {pos}"
            break
        length, kind = _FRAME.unpack_from(data, pos)
        stop = pos + _FRAME.size + length + _CRC.size
        if length > MAX_PAYLOAD_BYTES or stop > len(data):
            out.torn = f"a record of {length} bytes at byte {pos} goes past the file's end ({len(data)} bytes)"
            break
        payload = data[pos + _FRAME.size:stop - _CRC.size]
        (crc,) = _CRC.unpack_from(data, stop - _CRC.size)
        if crc != zlib.crc32(payload, zlib.crc32(data[pos:pos + _FRAME.size])):
            out.torn = f"the record at byte {pos} does not match its CRC"
            break
        try:
            rk = RecordKind(kind)
        except ValueError:
            out.torn = f"the record at byte {pos} has an unknown kind {kind}"
            break
        if out.header is None:
            if rk is not RecordKind.HEADER:
                raise DataError(f"{where}: its first record is a {rk.name}, not the run's header; move the file out "
                                "of the station's retention folder")
            out.header = _header(payload, where)
        else:
            out.records.append((rk, payload))
        pos = out.end = stop
    return out
