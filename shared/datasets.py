"""The report's dataset files as CSV: a header row, one row per pose or sample.

- ``accelMagData.csv``: one row per static pose, the mean raw counts ``ax,ay,az,mx,my,mz`` (and the
  gimbal angles ``pan_deg,roll_deg,tilt_deg`` of the pose, for plots; ignored by the fit).
- ``gyroXData.csv`` (and Y, Z): ``gx,gy,gz`` raw counts; the first and last rows are the stationary
  means before and after the rotation, the rows between are logged during it (``t_s`` is the time,
  ``target_deg`` the known rotation angle ``r``).

Other columns are ignored, so a file may carry more than a fit needs.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from shared.errors import DataError
from shared.sensor_model import FloatArray, SensorKind

COLUMNS: dict[SensorKind, tuple[str, str, str]] = {
    SensorKind.ACCEL: ("ax", "ay", "az"),
    SensorKind.MAG: ("mx", "my", "mz"),
    SensorKind.GYRO: ("gx", "gy", "gz"),
}
ACCEL_MAG_FILE = "accelMagData.csv"
GYRO_FILES = {0: "gyroXData.csv", 1: "gyroYData.csv", 2: "gyroZData.csv"}


def parse_table(text: str, required: Sequence[str], optional: Sequence[str], source: str) -> dict[str, FloatArray]:
    """The named columns of a CSV text (``required`` must be there; ``optional`` where present).

    Rows are counted as data rows, 1 = the first row after the header, in every message about this file.
    """
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{source}: the file is empty; expected a header row naming {', '.join(required)}") \
            from None
    missing = [c for c in required if c not in header]
    if missing:
        raise DataError(
            f"{source}: no column {', '.join(missing)} in the header ({', '.join(header)}); expected "
            f"columns {', '.join(required)}. Rename the columns or pick the right sensor."
        )
    names = [*required, *(c for c in optional if c in header)]
    idx = [header.index(c) for c in names]
    rows: list[list[float]] = []
    for row in reader:
        if not row or all(not cell.strip() for cell in row):
            continue
        try:
            rows.append([float(row[i]) for i in idx])
        except (ValueError, IndexError):
            raise DataError(
                f"{source}: data row {len(rows) + 1} has no number in column(s) {', '.join(names)}: {row!r}; "
                "expected numbers (NaN is allowed and refused later with its row)."
            ) from None
    if not rows:
        raise DataError(f"{source}: the file has a header but no data rows")
    table = np.asarray(rows, dtype=float)
    return {name: table[:, i] for i, name in enumerate(names)}


def parse_columns(text: str, columns: Sequence[str], source: str) -> FloatArray:
    """The named columns of a CSV text as a float array (rows, len(columns))."""
    table = parse_table(text, columns, (), source)
    return np.column_stack([table[c] for c in columns])


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise DataError(f"{path} is not UTF-8 text (byte {exc.start}); expected a CSV file with a header "
                        "row") from None


def read_columns(path: Path, columns: Sequence[str]) -> FloatArray:
    return parse_columns(_read_text(path), columns, str(path))


def read_optional_columns(path: Path, required: Sequence[str], optional: Sequence[str]) -> dict[str, FloatArray]:
    return parse_table(_read_text(path), required, optional, str(path))


def format_csv(columns: Mapping[str, np.ndarray | Sequence[float]]) -> str:
    """Columns of equal length as CSV text, full precision (repr) so a file round-trips exactly."""
    names = list(columns)
    data = [np.asarray(columns[n], dtype=float) for n in names]
    lengths = {len(d) for d in data}
    if len(lengths) != 1:
        raise ValueError(f"columns differ in length: {dict(zip(names, map(len, data), strict=True))}")
    out = io.StringIO()
    out.write(",".join(names) + "\n")
    for row in zip(*data, strict=True):
        out.write(",".join(repr(float(v)) for v in row) + "\n")
    return out.getvalue()
