"""Immutable result records: one sensor's calibration, its fit quality and the verdict.

These are what the solver produces and the results service files; they are frozen pydantic models so a
record cannot change after it is made, and every file carries a format version that loaders check.
"""

from __future__ import annotations

import json
import math
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, field_validator

from shared.errors import DataError
from shared.sensor_model import GainModel, SensorKind


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Verdict(StrEnum):
    PASS = "PASS"
    FAIL = "FAIL"
    #: No numbers: the data were refused or the solver did not converge.
    ERROR = "ERROR"


class LimitCheck(Frozen):
    """One measured figure against its window, OpenHTF style."""

    name: str
    value: float
    low: float | None = None
    high: float | None = None
    passed: bool


def nan_to_none(value: Any) -> Any:
    """A number that is not finite becomes ``None`` (JSON null), in nested lists too."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [nan_to_none(v) for v in value]
    return value


class FitQuality(Frozen):
    """How good a fit is, in the sensor's output units. A standard deviation that cannot be estimated
    is ``None`` (JSON null), never a made-up number."""

    n_samples: int
    rms: float
    max_abs_residual: float
    gain_std: list[float | None] | list[list[float | None]]
    bias_std: list[float | None]
    solver_status: str
    iterations: int
    residual_unit: str
    note: str = ""

    @field_validator("gain_std", "bias_std", mode="before")
    @classmethod
    def _unknown_is_none(cls, v: Any) -> Any:
        return nan_to_none(v)


class SensorCalibration(Frozen):
    """The calibration of one sensor of one unit: ``c = K u - b`` (eq. 1) and how well it fits."""

    sensor: SensorKind
    model: GainModel
    #: 3 numbers (diagonal model; ``None`` where an axis was not fitted) or a 3x3 matrix.
    gain: list[float | None] | list[list[float]]
    #: ``b`` in output units (eq. 1, 3); ``None`` where an axis was not fitted.
    bias: list[float | None]
    #: ``B`` in raw counts, with ``c = K (u - B)``.
    bias_raw: list[float]
    output_unit: str
    quality: FitQuality
    verdict: Verdict
    checks: list[LimitCheck] = []


class FitFailure(Frozen):
    """A fit that gave no numbers: the data were refused or the solver failed."""

    sensor: SensorKind
    model: GainModel
    verdict: Verdict = Verdict.ERROR
    reason: str


FORMAT = "linecal.calibration"
FORMAT_VERSION = 1

SensorResult = SensorCalibration | FitFailure


class CalibrationRecord(Frozen):
    """One unit's calibration from one run: what the results service files as ``calibration.json``."""

    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    unit_serial: str
    station: str
    line: str
    run_id: str
    slot: int
    started_at: str
    ended_at: str
    routine_name: str
    routine_hash: str
    software_version: str
    solver_version: str
    accel: SensorResult
    mag: SensorResult
    gyro: SensorResult
    verdict: Verdict

    @staticmethod
    def overall(results: list[SensorResult]) -> Verdict:
        verdicts = {r.verdict for r in results}
        if Verdict.ERROR in verdicts:
            return Verdict.ERROR
        return Verdict.FAIL if Verdict.FAIL in verdicts else Verdict.PASS


def load_record(text: str | bytes) -> CalibrationRecord:
    """Parse a ``calibration.json``; refuses a file of another format or an unknown version."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"calibration record is not JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise DataError(f"not a linecal calibration record (format {found!r}, expected {FORMAT!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise DataError(
            f"calibration record format version {doc.get('format_version')!r} is not known to this linecal "
            f"(it reads version {FORMAT_VERSION}); upgrade linecal to read it."
        )
    return CalibrationRecord.model_validate(doc)
