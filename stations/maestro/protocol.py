"""Maestro serial commands as bytes, and replies back to numbers. Pure functions; no I/O here.

Compact protocol: ``cmd ch lo hi``. Pololu protocol (several devices on one line):
``0xAA dev (cmd & 0x7F) ...``, device number 12 by default. 14-bit values go as two 7-bit data
bytes, low first; targets are in quarter-microseconds (1500 us = 6000). Replies are plain bytes: Get
Position and Get Errors answer two bytes, low first; Get Moving State one byte.
"""

from __future__ import annotations

SET_TARGET = 0x84
SET_SPEED = 0x87
SET_ACCELERATION = 0x89
GET_POSITION = 0x90
GET_MOVING_STATE = 0x93
GET_ERRORS = 0xA1
GO_HOME = 0xA2
POLOLU_START = 0xAA
DEFAULT_DEVICE = 12

#: Reply length of each command that answers.
REPLY_BYTES = {GET_POSITION: 2, GET_MOVING_STATE: 1, GET_ERRORS: 2}

#: Error register bits, from the Maestro user guide.
ERROR_BITS = (
    "serial_signal_error",
    "serial_overrun_error",
    "serial_buffer_full",
    "serial_crc_error",
    "serial_protocol_error",
    "serial_timeout_error",
    "script_stack_error",
    "script_call_stack_error",
    "script_program_counter_error",
)

COMMAND_NAMES = {
    SET_TARGET: "Set Target", SET_SPEED: "Set Speed", SET_ACCELERATION: "Set Acceleration",
    GET_POSITION: "Get Position", GET_MOVING_STATE: "Get Moving State", GET_ERRORS: "Get Errors",
    GO_HOME: "Go Home",
}


def _u14(value: int, what: str) -> bytes:
    if not 0 <= value <= 0x3FFF:
        raise ValueError(f"{what} {value} does not fit the 14 bits of a Maestro command (0..16383)")
    return bytes((value & 0x7F, (value >> 7) & 0x7F))


def _channel(channel: int) -> int:
    if not 0 <= channel <= 23:
        raise ValueError(f"channel {channel} is not a Maestro channel (0..23)")
    return channel


def frame(command: int, data: bytes, device: int | None) -> bytes:
    """Wrap a compact command for the Pololu protocol when a device number is given."""
    if device is None:
        return bytes((command,)) + data
    if not 0 <= device <= 127:
        raise ValueError(f"device number {device} is outside 0..127")
    return bytes((POLOLU_START, device, command & 0x7F)) + data


def set_target(channel: int, target_qus: int, device: int | None = None) -> bytes:
    return frame(SET_TARGET, bytes((_channel(channel),)) + _u14(target_qus, "target"), device)


def set_speed(channel: int, speed: int, device: int | None = None) -> bytes:
    """Speed limit in 0.25 us per 10 ms (0 = unlimited)."""
    return frame(SET_SPEED, bytes((_channel(channel),)) + _u14(speed, "speed"), device)


def set_acceleration(channel: int, acceleration: int, device: int | None = None) -> bytes:
    """Acceleration limit in 0.25 us per 10 ms per 80 ms (0 = unlimited, 1..255)."""
    if not 0 <= acceleration <= 255:
        raise ValueError(f"acceleration {acceleration} is outside 0..255")
    return frame(SET_ACCELERATION, bytes((_channel(channel),)) + _u14(acceleration, "acceleration"), device)


def get_position(channel: int, device: int | None = None) -> bytes:
    return frame(GET_POSITION, bytes((_channel(channel),)), device)


def get_moving_state(device: int | None = None) -> bytes:
    return frame(GET_MOVING_STATE, b"", device)


def get_errors(device: int | None = None) -> bytes:
    return frame(GET_ERRORS, b"", device)


def go_home(device: int | None = None) -> bytes:
    return frame(GO_HOME, b"", device)


def decode_u16(reply: bytes) -> int:
    """A two-byte reply (Get Position, Get Errors), low byte first."""
    if len(reply) != 2:
        raise ValueError(f"expected a 2-byte reply, got {len(reply)} byte(s)")
    return reply[0] | (reply[1] << 8)


def decode_errors(bits: int) -> list[str]:
    """Names of the error bits set; unknown bits as ``bit_N``."""
    names = [name for i, name in enumerate(ERROR_BITS) if bits & (1 << i)]
    names += [f"bit_{i}" for i in range(len(ERROR_BITS), 16) if bits & (1 << i)]
    return names
