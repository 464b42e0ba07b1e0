"""Immutable result records: one sensor's calibration, its fit quality and the verdict.

These are what the solver produces and the results service files; they are frozen pydantic models so a
record cannot change after it is made, and every file carries a format version that loaders check.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict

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


class FitQuality(Frozen):
    """How good a fit is, in the sensor's output units."""

    n_samples: int
    rms: float
    max_abs_residual: float
    gain_std: list[float] | list[list[float]]
    bias_std: list[float]
    solver_status: str
    iterations: int
    residual_unit: str
    note: str = ""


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
