"""PASS/FAIL limits: per sensor kind, windows on the fitted numbers, and the independent checks' limits.

A product file (``shared/product.py``) holds one ``Limits``; without a product only the sanity limits
below apply and a verdict cannot be PASS (it is UNRATED: nothing says what the unit should be).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import Field, model_validator

from shared.frozen import Frozen
from shared.records import COVERAGE_FACTOR, LimitCheck, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


class Window(Frozen):
    """A closed interval; either end may be open (``None``)."""

    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Window:
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"window low {self.low} is above high {self.high}")
        return self

    def check(self, name: str, value: float | None, unit: str = "", detail: str = "") -> LimitCheck:
        """A check of ``value``; a value that could not be measured (None, NaN) fails: no evidence."""
        v = _finite(value)
        ok = v is not None and (self.low is None or v >= self.low) and (self.high is None or v <= self.high)
        if v is None and not detail:
            detail = "could not be measured"
        return LimitCheck(name=name, value=v, low=self.low, high=self.high, passed=bool(ok), unit=unit,
                          detail=detail)


def not_done(name: str, reason: str, unit: str = "") -> LimitCheck:
    """A check that could not be made from these data: reported, neither passed nor failed."""
    return LimitCheck(name=name, value=None, passed=None, unit=unit, detail=reason)


class SensorLimits(Frozen):
    """Windows on one sensor's fitted numbers (output units) and ceilings on its residuals and uncertainty."""

    #: Nominal gain (output units per raw count) and the relative tolerance around it: every diagonal gain
    #: must lie in ``nominal * (1 +- tolerance)``. A datasheet gives both (sensitivity and its tolerance).
    gain_nominal: float | None = Field(default=None, gt=0)
    gain_tolerance_rel: float | None = Field(default=None, gt=0, lt=1)
    #: An explicit window on every diagonal gain instead of nominal and tolerance.
    gain: Window = Window()
    #: Window on every bias component ``b`` (output units).
    bias: Window = Window()
    #: Largest off-diagonal gain relative to the diagonal, ``|K_ij| / sqrt(K_ii K_jj)`` (full model).
    cross_axis_max_rel: float | None = Field(default=None, gt=0)
    rms_max: float | None = Field(default=None, gt=0)
    max_abs_residual_max: float | None = Field(default=None, gt=0)
    #: Ceilings on every gain's expanded uncertainty ``U = 2u`` relative to the gain, and on every bias's
    #: (output units): a calibration certificate states U, k = 2.
    gain_sd_max_rel: float | None = Field(default=None, gt=0)
    bias_sd_max: float | None = Field(default=None, gt=0)
    #: The gain model the line fits for this product; None: the line's default (the full 3x3 model).
    model: GainModel | None = None

    @model_validator(mode="after")
    def _one_gain_window(self) -> SensorLimits:
        if (self.gain_nominal is None) != (self.gain_tolerance_rel is None):
            raise ValueError("gain_nominal and gain_tolerance_rel go together: give both or neither")
        if self.gain_nominal is not None and (self.gain.low is not None or self.gain.high is not None):
            raise ValueError("give either gain_nominal with gain_tolerance_rel, or a gain window, not both")
        return self

    def gain_window(self) -> Window:
        if self.gain_nominal is not None and self.gain_tolerance_rel is not None:
            return Window(low=self.gain_nominal * (1 - self.gain_tolerance_rel),
                          high=self.gain_nominal * (1 + self.gain_tolerance_rel))
        return self.gain

    def evaluate(self, cal: SensorCalibration) -> list[LimitCheck]:
        """Every limit on the calibration's own numbers. Residual ceilings are skipped for the gyroscope:
        eq. 7 is exactly determined (one equation per unknown), so its residual is zero by construction;
        the rotation angle cross-check takes its place."""
        q = cal.quality
        unit = cal.output_unit
        checks: list[LimitCheck] = []
        if cal.sensor is not SensorKind.GYRO:
            checks.append(Window(high=self.rms_max).check("rms", q.rms, q.residual_unit))
            checks.append(Window(high=self.max_abs_residual_max).check("max_abs_residual", q.max_abs_residual,
                                                                       q.residual_unit))
        gains = cal.gain_diagonal()
        sds = cal.gain_std_diagonal()
        window = self.gain_window()
        for axis, value, sd in zip("xyz", gains, sds, strict=True):
            if value is None:
                continue
            checks.append(window.check(f"gain_{axis}", value, f"{unit} per count"))
            if self.gain_sd_max_rel is not None:
                rel = None if sd is None else COVERAGE_FACTOR * sd / abs(value)
                checks.append(Window(high=self.gain_sd_max_rel).check(
                    f"gain_U_{axis}", rel, "relative",
                    f"expanded uncertainty U = {COVERAGE_FACTOR:g}u of the gain" if sd is not None
                    else "the gain's uncertainty is not estimable"))
        for axis, b, sd in zip("xyz", cal.bias, q.bias_std, strict=True):
            if b is None:
                continue
            checks.append(self.bias.check(f"bias_{axis}", b, unit))
            if self.bias_sd_max is not None:
                checks.append(Window(high=self.bias_sd_max).check(
                    f"bias_U_{axis}", None if sd is None else COVERAGE_FACTOR * sd, unit,
                    f"expanded uncertainty U = {COVERAGE_FACTOR:g}u of the bias" if sd is not None
                    else "the bias's uncertainty is not estimable"))
        if self.cross_axis_max_rel is not None and cal.model.value == "full":
            K = np.asarray(cal.gain, dtype=float)
            worst = max(float(abs(K[i, j]) / math.sqrt(abs(K[i, i] * K[j, j])))
                        for i in range(3) for j in range(3) if i != j)
            checks.append(Window(high=self.cross_axis_max_rel).check("cross_axis", worst, "relative"))
        return checks


class CheckLimits(Frozen):
    """Limits of the independent checks: evidence from the gimbal's kinematics, the other sensors and the
    clock, not from a fit's agreement with itself. Defaults suit a MEMS IMU on the report's gimbal."""

    #: Rotation angle measured by the accelerometer or magnetometer against the commanded ``r`` of eq. 7.
    rotation_angle_max_error_deg: float = Field(default=1.0, gt=0)
    #: Angle between the calibrated gravity direction and the one the commanded pose predicts, worst and RMS.
    pose_angle_max_deg: float = Field(default=2.5, gt=0)
    pose_angle_rms_max_deg: float = Field(default=1.5, gt=0)
    #: Sample period measured against the station's clock, relative to the configured one.
    sample_period_max_error_rel: float = Field(default=1e-3, gt=0)
    #: Each segment's duration (from its sample count) against what the routine and servo speeds predict.
    segment_time_max_error_s: float = Field(default=1.0, gt=0)
    #: Stillness of every static pose and still window: gyro rate spread, gyro rate against the bias of the
    #: still windows, accelerometer spread.
    still_gyro_sd_max_dps: float = Field(default=0.5, gt=0)
    still_gyro_rate_max_dps: float = Field(default=0.5, gt=0)
    still_accel_sd_max_mps2: float = Field(default=0.15, gt=0)
    #: The verification phase (the routine's ``[verify]``): at each pose the fit did not use, the calibrated
    #: accelerometer's and magnetometer's magnitude against the field's (relative), the calibrated gravity
    #: direction against the one the pose predicts, and the spread of the angle between gravity and the
    #: Earth field over the poses (constant wherever the unit points), and the calibrated gyro at rest (its
    #: bias may drift since the fit's still windows: a looser limit than the still checks'). The gyro's
    #: integral over each move is held to ``rotation_angle_max_error_deg``.
    verify_field_magnitude_max_rel: float = Field(default=0.01, gt=0)
    verify_gravity_angle_max_deg: float = Field(default=2.5, gt=0)
    verify_dip_spread_max_deg: float = Field(default=2.0, gt=0)
    verify_gyro_rest_max_dps: float = Field(default=1.0, gt=0)


class Limits(Frozen):
    """Limits of every sensor kind and of the independent checks. The defaults only catch a broken fit."""

    accel: SensorLimits = SensorLimits(gain=Window(low=0.0), rms_max=0.1, max_abs_residual_max=0.3)
    mag: SensorLimits = SensorLimits(gain=Window(low=0.0), rms_max=0.02, max_abs_residual_max=0.06)
    gyro: SensorLimits = SensorLimits(gain=Window(low=0.0))
    checks: CheckLimits = CheckLimits()

    def sensor(self, kind: SensorKind) -> SensorLimits:
        limits: SensorLimits = getattr(self, kind.value)
        return limits


def all_passed(checks: Sequence[LimitCheck]) -> bool:
    """No check failed (a check not done does not fail)."""
    return all(c.passed is not False for c in checks)


def rate(cal: SensorCalibration, limits: SensorLimits, extra: Sequence[LimitCheck] = ()) -> SensorCalibration:
    """The calibration with its checks (its limits, then ``extra``: independent checks) and their verdict:
    FAIL if any check failed, else PASS (the unit's record says whether a product gave the limits)."""
    checks = [*limits.evaluate(cal), *extra]
    return cal.model_copy(update={"checks": checks,
                                  "verdict": Verdict.PASS if all_passed(checks) else Verdict.FAIL})
