"""The wire contract: sample blocks as bytes, events, keys."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from pydantic import ValidationError

from shared.errors import ConfigError, DataError
from shared.wire.keys import LineKeys, station_of
from shared.wire.messages import EVENT, RunAborted
from shared.wire.samples import SampleBlockHeader, decode_block, encode_block

HEADER = SampleBlockHeader(station="g1", run_id="r1", slot=0, unit_serial="U1", block=3, count=2, rate_hz=256.0,
                           t0_s=1.5)


def test_sample_block_layout_and_round_trip() -> None:
    seq = np.array([10, 11])
    data = np.arange(18).reshape(2, 9) - 5
    payload = encode_block(HEADER, seq, data)
    magic, n_head = struct.unpack_from("<4sI", payload)
    assert magic == b"LCS1"
    body = payload[8 + n_head:]
    assert body[:16] == struct.pack("<2q", 10, 11)  # seq as little-endian i64
    assert body[16:20] == struct.pack("<i", -5)  # then the counts as little-endian i32
    header, seq2, data2 = decode_block(payload)
    assert header == HEADER
    np.testing.assert_array_equal(seq2, seq)
    np.testing.assert_array_equal(data2, data)
    # the counts stay 4 bytes each (a run's blocks are held until it ends), in memory of their own
    assert data2.dtype == np.int32 and seq2.dtype == np.int64 and data2.flags.owndata and data2.flags.writeable


@pytest.mark.parametrize("payload, words", [
    (b"", "shorter"), (b"XXXX\x00\x00\x00\x00", "expected b'LCS1'"),
    (b"LCS1\x02\x00\x00\x00{}", "header is invalid"),
])
def test_malformed_blocks_are_data_errors(payload: bytes, words: str) -> None:
    with pytest.raises(DataError, match=words):
        decode_block(payload)


def test_truncated_block_is_refused() -> None:
    payload = encode_block(HEADER, np.array([1, 2]), np.zeros((2, 9), dtype=int))
    with pytest.raises(DataError, match="expected"):
        decode_block(payload[:-4])


def test_events_are_a_discriminated_union() -> None:
    ev = EVENT.validate_json(b'{"type": "run_aborted", "run_id": "r", "ended_at": "t", "reason": "x"}')
    assert isinstance(ev, RunAborted)
    with pytest.raises(ValidationError):
        EVENT.validate_json(b'{"type": "run_aborted", "run_id": "r"}')
    with pytest.raises(ValidationError):
        EVENT.validate_json(b'{"type": "nonsense"}')


def test_keys_and_names() -> None:
    keys = LineKeys("line-a")
    assert keys.station("g1", "samples") == "linecal/v1/line-a/station/g1/samples"
    assert station_of(keys.station("g1", "events")) == "g1"
    for bad in ("", "a/b", "*", "..", "../x", "x y", "$a"):
        with pytest.raises(ConfigError):
            keys.results_latest(bad)


def test_a_command_may_name_its_sender_and_one_without_is_taken_as_before() -> None:
    from shared.wire.commands import AbortCommand, HomeCommand, StartCommand, parse_command

    old = parse_command(b'{"command": "home"}')
    assert isinstance(old, HomeCommand) and old.user is None and old.sender() == ""
    cmd = parse_command(b'{"command": "abort", "reason": "jammed", "user": "alice.b@line-a"}')
    assert isinstance(cmd, AbortCommand) and cmd.user == "alice.b@line-a" and cmd.sender() == " from alice.b@line-a"
    start = StartCommand(serials={"0": "SN-1"}, user="bob")
    assert parse_command(start.model_dump_json().encode()) == start
    for bad in ("alice\nINFO forged", "", " alice", "a" * 65, "-alice", "al/ice"):
        refused = parse_command(json.dumps({"command": "home", "user": bad}).encode())
        assert isinstance(refused, str) and "user" in refused, bad
