"""Line-oriented IMU output: one sample per line, delimited columns (e.g. ``S,1234,ax,...,mz``)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from stations.imu.base import N_VALUES, AdapterStats, RawBlock
from stations.serialport import open_port, read_waiting

VALUE_COLUMNS = ("ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")


class LineFormat(BaseModel):
    """Column order names each field: the nine values, optional ``seq`` and ``tag``, ``_`` to skip."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    kind: Literal["line"] = "line"
    delimiter: str = ","
    columns: tuple[str, ...] = ("tag", "seq", *VALUE_COLUMNS)
    #: Value of the tag column on sample lines; other lines (status, echo) are skipped, not garbage.
    tag: str | None = "S"
    rate_hz: float = Field(default=256.0, gt=0)
    baudrate: int = 921600

    @model_validator(mode="after")
    def _complete(self) -> LineFormat:
        missing = [c for c in VALUE_COLUMNS if c not in self.columns]
        unknown = [c for c in self.columns if c not in (*VALUE_COLUMNS, "seq", "tag", "_")]
        if missing or unknown:
            raise ValueError(f"columns must name {', '.join(VALUE_COLUMNS)} once each (missing {missing}, unknown "
                             f"{unknown}); use '_' for a column to skip")
        return self


def parse_line(line: bytes, fmt: LineFormat) -> tuple[int | None, list[int]] | Literal[False] | None:
    """``(seq, nine values)`` for a sample line, None for a line of another tag, False for garbage."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return False
    if not text:
        return None
    cells = text.split(fmt.delimiter)
    if len(cells) != len(fmt.columns):
        if fmt.tag is not None and "tag" in fmt.columns and cells[fmt.columns.index("tag")].strip() != fmt.tag:
            return None
        return False
    values = [0] * N_VALUES
    seq: int | None = None
    try:
        for name, cell in zip(fmt.columns, cells, strict=True):
            if name == "tag":
                if fmt.tag is not None and cell.strip() != fmt.tag:
                    return None
            elif name == "seq":
                seq = int(cell)
            elif name != "_":
                values[VALUE_COLUMNS.index(name)] = int(cell)
    except ValueError:
        return False
    return seq, values


class LineImu:
    """An IMU that prints one line per sample over a serial port."""

    def __init__(self, port: str, fmt: LineFormat, timeout_s: float = 0.02) -> None:
        self.port = port
        self.fmt = fmt
        self.rate_hz = fmt.rate_hz
        self.stats = AdapterStats()
        self._serial = open_port(port, baudrate=fmt.baudrate, timeout_s=timeout_s, what="IMU")
        self._buffer = b""
        self._next_seq = 0

    def read_available(self) -> RawBlock:
        chunk = read_waiting(self._serial, self.port)
        self._buffer += chunk
        *lines, self._buffer = self._buffer.split(b"\n")
        if len(self._buffer) > 4096:  # a line that never ends is garbage too
            self.stats.garbage += 1
            self._buffer = b""
        seqs: list[int] = []
        rows: list[list[int]] = []
        for line in lines:
            parsed = parse_line(line, self.fmt)
            if parsed is False:
                self.stats.garbage += 1
                self.stats.note(f"skipped {line[:60]!r}")
            elif parsed is not None:
                seq, values = parsed
                if seq is None:
                    seq = self._next_seq
                self._next_seq = seq + 1
                seqs.append(seq)
                rows.append(values)
        self.stats.samples += len(rows)
        if not rows:
            return RawBlock.empty()
        return RawBlock(np.asarray(seqs, dtype=np.int64), np.asarray(rows, dtype=np.int64))

    def close(self) -> None:
        self._serial.close()
