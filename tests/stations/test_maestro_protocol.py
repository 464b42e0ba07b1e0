"""Byte vectors from the Pololu Maestro user guide (serial command reference)."""

from __future__ import annotations

import pytest

from stations.maestro import protocol as p
from stations.sim.maestro_fake import MaestroParser


def test_set_target_compact_and_pololu() -> None:
    # "channel 2 to 1500 us": 6000 quarter-us = 0x70, 0x2E
    assert p.set_target(2, 6000) == bytes([0x84, 0x02, 0x70, 0x2E])
    assert p.set_target(2, 6000, device=12) == bytes([0xAA, 0x0C, 0x04, 0x02, 0x70, 0x2E])


def test_set_speed_and_acceleration() -> None:
    # "speed of channel 5 to 140 (3.5 us/ms)": 0x87, 0x05, 0x0C, 0x01
    assert p.set_speed(5, 140) == bytes([0x87, 0x05, 0x0C, 0x01])
    assert p.set_acceleration(5, 4) == bytes([0x89, 0x05, 0x04, 0x00])
    assert p.set_speed(5, 140, device=12) == bytes([0xAA, 0x0C, 0x07, 0x05, 0x0C, 0x01])


def test_queries() -> None:
    assert p.get_position(0) == bytes([0x90, 0x00])
    assert p.get_position(0, device=12) == bytes([0xAA, 0x0C, 0x10, 0x00])
    assert p.get_moving_state() == bytes([0x93])
    assert p.get_errors() == bytes([0xA1])
    assert p.get_errors(device=12) == bytes([0xAA, 0x0C, 0x21])
    assert p.go_home() == bytes([0xA2])


def test_replies_decode_low_byte_first() -> None:
    assert p.decode_u16(bytes([0x70, 0x17])) == 6000
    assert p.decode_errors(0x0000) == []
    assert p.decode_errors(0x0010) == ["serial_protocol_error"]
    assert p.decode_errors(0x0001 | 0x0100) == ["serial_signal_error", "script_program_counter_error"]
    with pytest.raises(ValueError):
        p.decode_u16(b"\x01")


def test_values_out_of_range_are_refused() -> None:
    with pytest.raises(ValueError, match="14 bits"):
        p.set_target(0, 20000)
    with pytest.raises(ValueError, match="channel"):
        p.set_target(24, 6000)


def test_fake_parser_reads_both_protocols_and_flags_bad_bytes() -> None:
    parser = MaestroParser()
    stream = p.set_target(1, 6480) + p.get_position(1, device=12) + p.go_home()
    # split anywhere: the parser keeps partial commands
    cmds = parser.feed(stream[:3]) + parser.feed(stream[3:])
    assert cmds == [(0x84, bytes([1, 0x50, 0x32]), None), (0x90, bytes([1]), 12), (0xA2, b"", None)]
    assert parser.errors == 0
    assert parser.feed(bytes([0x05])) == []  # a data byte where a command was expected
    assert p.decode_errors(parser.errors) == ["serial_protocol_error"]
