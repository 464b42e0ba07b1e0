"""The byte format of a retained run on disk: records framed with their length and a CRC, so that a file cut
anywhere decodes to the whole records before the cut; other formats and versions are refused, never cut."""

from __future__ import annotations

import pytest

from shared.errors import DataError
from stations.retention_format import (
    PREAMBLE_BYTES,
    Header,
    RecordKind,
    decode_file,
    encode_header,
    encode_preamble,
    encode_record,
)

#: A samples record holding b"ab": length 2, kind 1, the payload, CRC-32 of the five frame bytes and the payload.
SAMPLES_AB = bytes.fromhex("0000000201" "6162" "e9fd2750")
PREAMBLE_V1 = bytes.fromhex("4c435254" "0001" "0000")  # "LCRT", version 1, reserved
HEADER_ST1_R1 = PREAMBLE_V1 + bytes.fromhex(
    "0000002e00" + b'{"order": 3, "run_id": "r1", "station": "st1"}'.hex() + "31206b0d")


def test_records_and_the_header_encode_to_the_documented_bytes() -> None:
    assert encode_preamble() == PREAMBLE_V1 and len(PREAMBLE_V1) == PREAMBLE_BYTES
    assert encode_record(RecordKind.SAMPLES, b"ab") == SAMPLES_AB
    assert encode_header("st1", "r1", 3) == HEADER_ST1_R1
    assert encode_record(RecordKind.EVENT, b"")[:5] == bytes.fromhex("0000000002")


def test_a_whole_file_decodes_to_its_header_and_records_in_order() -> None:
    data = HEADER_ST1_R1 + SAMPLES_AB + encode_record(RecordKind.EVENT_END, b'{"type": "run_aborted"}')
    decoded = decode_file(data)
    assert decoded.header == Header(station="st1", run_id="r1", order=3)
    assert decoded.records == [(RecordKind.SAMPLES, b"ab"), (RecordKind.EVENT_END, b'{"type": "run_aborted"}')]
    assert decoded.end == len(data) and decoded.torn == ""


def test_a_file_cut_at_any_byte_keeps_the_whole_records_before_the_cut() -> None:
    records = [encode_record(RecordKind.SAMPLES, bytes([i]) * (i * 7)) for i in range(4)]
    whole = HEADER_ST1_R1 + b"".join(records)
    ends = [len(HEADER_ST1_R1) + sum(len(r) for r in records[:n]) for n in range(len(records) + 1)]
    for cut in range(len(HEADER_ST1_R1), len(whole)):
        decoded = decode_file(whole[:cut])
        kept = max(n for n, end in enumerate(ends) if end <= cut)
        assert decoded.end == ends[kept] and len(decoded.records) == kept, cut
        assert bool(decoded.torn) == (cut != ends[kept]), cut


def test_a_damaged_record_ends_the_file_there() -> None:
    body = bytearray(HEADER_ST1_R1 + SAMPLES_AB + SAMPLES_AB)
    body[len(HEADER_ST1_R1) + len(SAMPLES_AB) + 5] ^= 0x01  # the second record's payload, one bit
    decoded = decode_file(bytes(body))
    assert len(decoded.records) == 1 and decoded.end == len(HEADER_ST1_R1) + len(SAMPLES_AB)
    assert "does not match its CRC" in decoded.torn
    # a length past the file's end (a torn frame) and an unknown kind are torn tails too
    assert "past the file's end" in decode_file(HEADER_ST1_R1 + bytes.fromhex("ffffff0001")).torn
    odd = bytes.fromhex("0000000063" "1299c7ff")  # an empty record of kind 99, its CRC right
    assert "unknown kind 99" in decode_file(HEADER_ST1_R1 + odd).torn


def test_a_file_shorter_than_its_header_has_no_header() -> None:
    assert decode_file(PREAMBLE_V1[:5]).header is None
    cut = decode_file(HEADER_ST1_R1[:-1])
    assert cut.header is None and cut.records == [] and cut.torn


def test_other_formats_and_versions_are_refused_naming_the_file_and_the_fix() -> None:
    with pytest.raises(DataError, match=r"r1\.run is in retention format version 2; this linecal reads version 1"):
        decode_file(encode_preamble(2) + HEADER_ST1_R1[PREAMBLE_BYTES:], "r1.run")
    with pytest.raises(DataError, match="is not a linecal retention file"):
        decode_file(b"PK\x03\x04" + bytes(20), "x.run")
    with pytest.raises(DataError, match="its first record is a SAMPLES, not the run's header"):
        decode_file(PREAMBLE_V1 + SAMPLES_AB, "x.run")
    with pytest.raises(DataError, match="header record is not a run's header"):
        decode_file(PREAMBLE_V1 + encode_record(RecordKind.HEADER, b'{"station": "st1"}'), "x.run")
