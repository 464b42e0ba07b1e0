"""Finding a unit's calibration in a results directory: one run, the one in force at a date, or the latest; and
when there is none, a message that says what is there instead."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

from services.results.store import ResultStore
from shared.errors import DataError
from shared.records import CalibrationRecord


def find_record(out: Path, serial: str, at: datetime | None = None,
                run: str | None = None) -> tuple[CalibrationRecord, Path]:
    """A unit's record from the results directory and the path of its ``calibration.json``: one run, the one in
    force at ``at``, or the latest; ``DataError`` saying what is there when it is not."""
    with ResultStore(out, create=False) as store:
        if run is not None:
            found = store.run_file(serial, run)
        elif at is not None:
            found = store.at_file(serial, at)
        else:
            found = store.latest_file(serial)
        runs = store.runs(serial) if found is None else []
    if found is not None:
        return found
    if not runs:
        raise DataError(f"no calibration of unit {serial!r} is stored in {out}; `linecal results list --out {out}` "
                        "lists the units there")
    if run is not None:
        raise DataError(f"unit {serial!r} has no run {run!r} in {out}; its runs: "
                        + ", ".join(r.run_id for r in runs))
    raise DataError(f"unit {serial!r} had no calibration yet at {at.isoformat() if at else '?'}: its first ended at "
                    f"{runs[0].ended_at} (`linecal results history {serial} --out {out}`)")
