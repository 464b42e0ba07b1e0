"""PASS/FAIL limits for a calibration, one set per sensor kind (configuration, frozen)."""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict, model_validator

from shared.records import LimitCheck


class Window(BaseModel):
    """A closed interval; either end may be open (``None``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Window:
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"window low {self.low} is above high {self.high}")
        return self

    def check(self, name: str, value: float) -> LimitCheck:
        ok = (self.low is None or value >= self.low) and (self.high is None or value <= self.high)
        return LimitCheck(name=name, value=value, low=self.low, high=self.high, passed=bool(ok))


class SensorLimits(BaseModel):
    """Windows on the fitted numbers and ceilings on the residuals, in the sensor's output units."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    #: Window on every diagonal gain entry (output units per raw count).
    gain: Window = Window()
    #: Window on every bias component ``b`` (output units).
    bias: Window = Window()
    rms_max: float | None = None
    max_abs_residual_max: float | None = None

    def evaluate(
        self, gain_diag: Sequence[float | None], bias: Sequence[float], rms: float, max_abs: float
    ) -> list[LimitCheck]:
        checks = [
            Window(high=self.rms_max).check("rms", rms),
            Window(high=self.max_abs_residual_max).check("max_abs_residual", max_abs),
        ]
        for axis, value in zip("xyz", gain_diag, strict=True):
            if value is not None:
                checks.append(self.gain.check(f"gain_{axis}", value))
        for axis, value in zip("xyz", bias, strict=True):
            checks.append(self.bias.check(f"bias_{axis}", value))
        return checks


class Limits(BaseModel):
    """Limits of every sensor kind. The defaults only catch a broken fit; a line sets its product's."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    accel: SensorLimits = SensorLimits(gain=Window(low=0.0), rms_max=0.1, max_abs_residual_max=0.3)
    mag: SensorLimits = SensorLimits(gain=Window(low=0.0), rms_max=0.02, max_abs_residual_max=0.06)
    gyro: SensorLimits = SensorLimits(gain=Window(low=0.0), max_abs_residual_max=0.5)
