"""The simulated unit's calibration register and its byte protocol (NMEA style). Pure: no I/O.

Commands to the unit (``HH``: the XOR of the bytes between ``$`` and ``*``, two hex digits)::

    $CAL,W,<36 numbers>*HH\\r\\n   write the register: per sensor (accel, mag, gyro) K row-major (9), then b (3)
    $CAL,RAW*HH\\r\\n             report raw counts again

Replies, each a line of its own in the unit's sample stream::

    $CAL,OK,<first_seq>*HH\\n     done; the sample with this sequence number is the first in the new mode
    $CAL,ERR,<reason>*HH\\n       refused (bad checksum, wrong field count, a number that is not finite...);
                                the register is unchanged

Once written, every sample is reported calibrated by eq. 1, ``c = K u - b`` (``u`` the unit's raw counts),
in counts of the unit's fixed output scale (``OUTPUT_LSB``), clipped to the output's integer range.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Literal

from shared.errors import DataError
from shared.wire.results import SensorParameters, UnitParameters

#: The simulated unit's calibrated output, per count: accel m/s^2, mag field units, gyro deg/s.
ACCEL_LSB_MPS2 = 1e-3
MAG_LSB = 1e-4
GYRO_LSB_DPS = 1.0 / 64.0
OUTPUT_LSB: dict[str, float] = {"accel": ACCEL_LSB_MPS2, "mag": MAG_LSB, "gyro": GYRO_LSB_DPS}
#: Integer range of a calibrated value: frames carry int16, lines int32.
FRAME_RANGE = (-(2**15), 2**15 - 1)
LINE_RANGE = (-(2**31), 2**31 - 1)

#: The register's sensors in the order of ``$CAL,W`` (not the sample columns' order, accel gyro mag).
SENSORS = ("accel", "mag", "gyro")
#: Numbers per sensor (K row-major, then b) and in a whole write.
PER_SENSOR = 12
N_VALUES = PER_SENSOR * len(SENSORS)

ErrReason = Literal["bad-checksum", "field-count", "non-finite", "not-a-number", "unknown-command", "framing"]


class CalProtocolError(DataError):
    """A command or reply of the calibration protocol is malformed; ``reason`` is the unit's word for it."""

    def __init__(self, message: str, reason: ErrReason) -> None:
        super().__init__(message)
        self.reason: ErrReason = reason


def checksum(body: bytes) -> int:
    """XOR of the bytes (those between ``$`` and ``*``)."""
    x = 0
    for c in body:
        x ^= c
    return x


def sentence(body: str, end: bytes = b"\r\n") -> bytes:
    """``$<body>*HH`` and the line ending."""
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{checksum(raw):02X}".encode() + end


def split_sentence(line: bytes) -> list[str]:
    """The comma-separated fields of ``$...*HH`` (line ending optional), checksum verified."""
    text = line.rstrip(b"\r\n")
    if not text.startswith(b"$") or len(text) < 4 or text[-3:-2] != b"*":
        raise CalProtocolError(f"not a $...*HH sentence: {line[:60]!r}; expected '$', the fields, '*' and two hex "
                               "digits", "framing")
    body, given = text[1:-3], text[-2:]
    try:
        want = int(given.decode("ascii"), 16)
        fields = body.decode("ascii")
    except (UnicodeDecodeError, ValueError):
        raise CalProtocolError(f"sentence {line[:60]!r} is not ASCII with a hex checksum", "framing") from None
    if want != checksum(body):
        raise CalProtocolError(f"sentence {line[:60]!r} has checksum {given.decode()} but its bytes give "
                               f"{checksum(body):02X}: it was corrupted in transit; send it again", "bad-checksum")
    return fields.split(",")


# -- commands ------------------------------------------------------------------------------------------
def flatten(parameters: UnitParameters) -> list[float]:
    """The 36 numbers of a write, in its order."""
    values: list[float] = []
    for kind in SENSORS:
        p: SensorParameters = getattr(parameters, kind)
        if len(p.gain) != 3 or any(len(row) != 3 for row in p.gain) or len(p.bias) != 3:
            raise DataError(f"{kind} parameters have a {len(p.gain)}-row gain and {len(p.bias)} biases; the "
                            "register takes a 3x3 gain K and 3 biases b per sensor")
        values += [float(v) for row in p.gain for v in row] + [float(v) for v in p.bias]
    return values


def encode_write_values(values: list[float]) -> bytes:
    """``$CAL,W,...``: the numbers as repr floats (every digit of the double goes over the wire)."""
    if len(values) != N_VALUES:
        raise DataError(f"a register write holds {N_VALUES} numbers, not {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise DataError("a register write holds finite numbers only; the parameters have a NaN or infinity")
    return sentence("CAL,W," + ",".join(repr(float(v)) for v in values))


def encode_write(parameters: UnitParameters) -> bytes:
    return encode_write_values(flatten(parameters))


def encode_raw() -> bytes:
    return sentence("CAL,RAW")


@dataclass(frozen=True)
class Register:
    """What a write stores: per sensor K (3x3, row-major tuples) and b."""

    values: tuple[float, ...]  # the 36 numbers in the write's order

    def gain(self, kind: str) -> tuple[tuple[float, float, float], ...]:
        o = SENSORS.index(kind) * PER_SENSOR
        v = self.values
        return tuple((v[o + 3 * r], v[o + 3 * r + 1], v[o + 3 * r + 2]) for r in range(3))

    def bias(self, kind: str) -> tuple[float, float, float]:
        o = SENSORS.index(kind) * PER_SENSOR + 9
        return self.values[o], self.values[o + 1], self.values[o + 2]

    def with_bit_flipped(self, index: int, bit: int) -> Register:
        """The register with one value's float32 image changed in one bit (a flash write error)."""
        values = list(self.values)
        values[index] = flip_float32_bit(values[index], bit)
        return Register(tuple(values))


def flip_float32_bit(value: float, bit: int) -> float:
    """``value`` stored as float32 with bit ``bit`` (0: mantissa LSB, 22: its top, 31: sign) flipped."""
    (image,) = struct.unpack("<I", struct.pack("<f", value))
    (out,) = struct.unpack("<f", struct.pack("<I", image ^ (1 << bit)))
    return float(out)


@dataclass(frozen=True)
class WriteCommand:
    register: Register


@dataclass(frozen=True)
class RawCommand:
    pass


def parse_command(line: bytes) -> WriteCommand | RawCommand:
    """A command line (its ending optional); ``CalProtocolError`` with the reason the unit replies."""
    fields = split_sentence(line)
    if fields[:2] == ["CAL", "RAW"] and len(fields) == 2:
        return RawCommand()
    if fields[:2] != ["CAL", "W"]:
        raise CalProtocolError(f"unknown command {','.join(fields[:2])!r}; the unit knows CAL,W and CAL,RAW",
                               "unknown-command")
    numbers = fields[2:]
    if len(numbers) != N_VALUES:
        raise CalProtocolError(f"CAL,W carries {len(numbers)} numbers; it takes {N_VALUES} (accel, mag, gyro: K "
                               "row-major 9, then b 3)", "field-count")
    try:
        values = tuple(float(x) for x in numbers)
    except ValueError:
        raise CalProtocolError("CAL,W carries a field that is not a number", "not-a-number") from None
    if not all(math.isfinite(v) for v in values):
        raise CalProtocolError("CAL,W carries a NaN or infinity; every number of the register is finite",
                               "non-finite")
    return WriteCommand(Register(values))


# -- replies -------------------------------------------------------------------------------------------
def encode_ok(first_seq: int) -> bytes:
    return sentence(f"CAL,OK,{first_seq}", b"\n")


def encode_err(reason: str) -> bytes:
    return sentence(f"CAL,ERR,{reason}", b"\n")


@dataclass(frozen=True)
class Ok:
    first_seq: int


@dataclass(frozen=True)
class Err:
    reason: str


def parse_reply(line: bytes) -> Ok | Err:
    """A reply line (its ending optional); ``DataError`` for anything that is not a good ``$CAL`` reply."""
    fields = split_sentence(line)
    if len(fields) == 3 and fields[:2] == ["CAL", "OK"] and fields[2].isdigit():
        return Ok(int(fields[2]))
    if len(fields) == 3 and fields[:2] == ["CAL", "ERR"]:
        return Err(fields[2])
    raise DataError(f"reply {line[:60]!r} is neither $CAL,OK,<seq> nor $CAL,ERR,<reason>")
