"""Line-oriented IMU output: one sample per line, delimited columns (e.g. ``S,1234,ax,...,mz``).

The ``seq`` column is the device's sample counter, ``seq_bits`` wide (16 by default: it wraps every
256 s at 256 Hz); it is unwrapped, and a gap in it is a lost sample, counted and left in ``seq``. A
device without a counter cannot show lost lines; the decoder then takes a garbled sample line (its tag
matches, or there is no tag, but it does not parse) as one lost sample, the likeliest reading. A line
starting with ``$`` is the device's reply to a command: it goes to the adapter's replies, not the samples.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from shared.frozen import Frozen
from stations.imu.base import N_VALUES, REPLY_START, AdapterStats, RawBlock, ReplyStore, SeqUnwrapper
from stations.imu.port import SerialImu

VALUE_COLUMNS = ("ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")


class LineFormat(Frozen):
    """Column order names each field: the nine values, optional ``seq`` and ``tag``, ``_`` to skip."""

    kind: Literal["line"] = "line"
    delimiter: str = ","
    columns: tuple[str, ...] = ("tag", "seq", *VALUE_COLUMNS)
    #: Value of the tag column on sample lines; other lines (status, echo) are skipped, not garbage.
    tag: str | None = "S"
    rate_hz: float = Field(default=256.0, gt=0)
    baudrate: int = 921600
    #: Width of the device's sample counter (the ``seq`` column) in bits; it wraps at ``2**seq_bits``.
    seq_bits: int = Field(default=16, ge=1, le=62)

    @property
    def has_counter(self) -> bool:
        """The lines carry the device's sample counter, so a lost sample shows as a gap."""
        return "seq" in self.columns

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


def looks_like_sample(line: bytes, fmt: LineFormat) -> bool:
    """A line that does not parse, but whose tag says it was a sample (or there is no tag to tell)."""
    if fmt.tag is None or "tag" not in fmt.columns:
        return True
    cells = line.decode("ascii", errors="replace").strip().split(fmt.delimiter)
    i = fmt.columns.index("tag")
    return len(cells) > i and cells[i].strip() == fmt.tag


class LineDecoder:
    """Feed bytes, get samples with their unwrapped sequence numbers; keeps a partial line between calls.
    No I/O."""

    #: A line longer than this never ends: garbage.
    MAX_LINE_BYTES = 4096

    def __init__(self, fmt: LineFormat, stats: AdapterStats | None = None, replies: ReplyStore | None = None) -> None:
        self.fmt = fmt
        self.stats = stats or AdapterStats()
        self.replies = replies if replies is not None else ReplyStore()
        self._counter = SeqUnwrapper(fmt.seq_bits, self.stats)
        self._buffer = b""

    def feed(self, data: bytes) -> RawBlock:
        self._buffer += data
        *lines, self._buffer = self._buffer.split(b"\n")
        if len(self._buffer) > self.MAX_LINE_BYTES:
            self._garbage(self._buffer)
            self._buffer = b""
        seqs: list[int] = []
        rows: list[list[int]] = []
        for line in lines:
            parsed = parse_line(line, self.fmt)
            if not isinstance(parsed, tuple) and line[:1] == bytes([REPLY_START]):
                self.replies.add(line)  # not a sample (a device may tag its samples with '$' too): a reply
            elif parsed is False:
                self._garbage(line)
            elif parsed is not None:
                counter, values = parsed
                seq = self._counter.next() if counter is None else self._counter.unwrap(counter)
                if seq is not None:
                    seqs.append(seq)
                    rows.append(values)
        self.stats.samples += len(rows)
        return RawBlock.of(seqs, rows)

    def _garbage(self, line: bytes) -> None:
        self.stats.garbage += 1
        self.stats.note(f"skipped {line[:60]!r}")
        if "seq" not in self.fmt.columns and looks_like_sample(line, self.fmt):
            self._counter.lost()  # no counter to tell: a garbled sample line is a lost sample


class LineImu(SerialImu):
    """An IMU that prints one line per sample over a serial port, and answers commands with ``$`` lines."""

    def __init__(self, port: str, fmt: LineFormat, timeout_s: float = 0.02) -> None:
        self.fmt = fmt
        super().__init__(port, LineDecoder(fmt), fmt.rate_hz, fmt.baudrate, timeout_s)
