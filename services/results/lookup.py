"""Finding a unit's calibration in a results directory or the plant database: one run, the one in force at a date,
or the latest; and when there is none, a message that says what is there instead."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from services.results.database import redacted
from services.results.reader import RecordIndex
from shared.errors import ConfigError, DataError
from shared.records import CalibrationRecord


@dataclass(frozen=True)
class Where:
    """Where look-ups read: a results directory's ``index.sqlite`` (``out``), or the plant database
    (``database``: every line's rows; ``line``: only units tested on that line)."""

    out: Path | None = None
    database: str | None = None
    line: str | None = None

    def __post_init__(self) -> None:
        if self.out is None and self.database is None:
            raise ConfigError("say where to look: --out DIR (a results directory), --database URL (the plant's "
                              "record database) or --config results.toml (its `database`, or its `out`)")

    def open(self) -> RecordIndex:
        return RecordIndex(None if self.database is not None else self.out, self.database)

    def options(self) -> str:
        """The same place as options of ``linecal results``, for messages."""
        if self.database is None:
            return f"--out {self.out}"
        return f"--database {redacted(self.database)}" + (f" --line {self.line}" if self.line else "")

    def __str__(self) -> str:
        if self.database is None:
            return str(self.out.resolve() if self.out is not None else None)
        return f"the record database {redacted(self.database)}" + (f" (line {self.line})" if self.line else "")


def find_record(where: Where, serial: str, at: datetime | None = None,
                run: str | None = None) -> tuple[CalibrationRecord, Path]:
    """A unit's record and the path of its ``calibration.json``: one run, the one in force at ``at``, or the
    latest; ``DataError`` saying what is there when it is not."""
    with where.open() as index:
        if run is not None:
            found = index.run_file(serial, run, where.line)
        elif at is not None:
            found = index.at_file(serial, at, where.line)
        else:
            found = index.latest_file(serial, where.line)
        runs = index.runs(serial, where.line) if found is None else []
    if found is not None:
        return found
    if not runs:
        raise DataError(f"no calibration of unit {serial!r} is stored in {where}; `linecal results list "
                        f"{where.options()}` lists the units there")
    if run is not None:
        raise DataError(f"unit {serial!r} has no run {run!r} in {where}; its runs: "
                        + ", ".join(r.run_id for r in runs))
    raise DataError(f"unit {serial!r} had no calibration yet at {at.isoformat() if at else '?'}: its first ended at "
                    f"{runs[0].ended_at} (`linecal results history {serial} {where.options()}`)")

