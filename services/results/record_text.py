"""A stored calibration as text, as ``linecal results show`` prints it and the unit's page writes its numbers:
each figure with its expanded uncertainty ``U = 2u`` (k = 2, as a calibration certificate states it), the
budget's largest terms, the failed and unmade checks, the verification pose by pose."""

from __future__ import annotations

import math
from typing import Any

from shared.records import COVERAGE_FACTOR, BudgetTerm, CalibrationRecord, LimitCheck, SensorCalibration, Verification


def with_sd(value: float | None, sd: float | None) -> str:
    """A number with its standard deviation, to the sd's second significant digit: ``5.9912e-04 ± 1.2e-07``."""
    if value is None:
        return "n/a"
    if sd is None or not math.isfinite(sd) or sd <= 0:
        return f"{value:.6g} (sd n/a)"
    digits = 2 if value == 0 else max(1, math.floor(math.log10(abs(value))) - math.floor(math.log10(sd)) + 2)
    return f"{value:.{min(digits, 12)}g} ± {sd:.2g}"


def expanded(u: Any) -> Any:
    """A standard uncertainty (a number, a list, or a 3x3 list) as the expanded one, ``U = k u``."""
    if isinstance(u, list):
        return [expanded(v) for v in u]
    return None if u is None else COVERAGE_FACTOR * u


def with_U(value: float | None, u: float | None) -> str:
    """A number with its expanded uncertainty ``U = 2u``, to U's second significant digit."""
    return with_sd(value, expanded(u))


def _vector(values: Any, sds: Any) -> str:
    """Numbers (or a 3x3 gain) each with the spread given beside it."""
    if values and isinstance(values[0], list):  # a 3x3 gain
        return "[" + "; ".join(_vector(v, s) for v, s in zip(values, sds, strict=True)) + "]"
    return "[" + ", ".join(with_sd(v, s) for v, s in zip(values, sds, strict=True)) + "]"


def _diagonal_rel(term: BudgetTerm, gains: list[float | None]) -> float:
    """A term's largest standard uncertainty of a diagonal gain, relative to that gain."""
    sd = [row[i] if isinstance(row, list) else row for i, row in enumerate(term.gain)]
    rel = [abs(u / g) for u, g in zip(sd, gains, strict=True) if u is not None and g]
    return max(rel, default=0.0)


def budget_line(cal: SensorCalibration) -> str:
    """The budget's terms, largest first, each by its largest standard uncertainty of a diagonal gain
    (relative to that gain) and of a bias: where the uncertainty comes from, in one line."""
    terms: list[BudgetTerm] = cal.quality.uncertainty_budget
    if not terms:
        return ""
    gains = cal.gain_diagonal()
    ranked = sorted(terms, key=lambda t: -_diagonal_rel(t, gains))
    parts = [f"{t.name} {_diagonal_rel(t, gains):.2g} / {max((b for b in t.bias if b is not None), default=0.0):.2g}"
             for t in ranked if _diagonal_rel(t, gains) > 0 or any(t.bias)]
    return "budget (u: gain relative / bias " + cal.output_unit.split(" (")[0] + "): " + ", ".join(parts)


def _verification_lines(v: Verification) -> list[str]:
    """The verification phase: how it was read, and per pose the calibrated figures its checks judge."""
    how = (f"read from the unit after the write ({v.writer})" if v.output == "unit" and v.writer else
           "read from the unit after the write" if v.output == "unit" else "applied on the line to raw counts")
    lines = [f"  verification: {how}, {len(v.poses)} pose(s)" + (f"; {v.reason}" if v.reason else "")]
    if v.poses:
        lines.append(f"  {'':<4}{'pose (pan, roll, tilt) deg':<28}{'|a| err %':>10}{'|m| err %':>10}"
                     f"{'gravity deg':>12}{'dip deg':>9}{'move deg':>10}{'gyro deg':>10}")
    for p in v.poses:
        pose = ", ".join(f"{x:g}" for x in p.pose_deg)
        move = "" if p.move_angle_deg is None else f"{p.move_angle_deg:.2f}"
        gyro = "" if p.move_gyro_deg is None else f"{p.move_gyro_deg:.2f}"
        lines.append(f"  {'':<4}{pose:<28}{100 * p.accel_magnitude_error_rel:>10.3f}"
                     f"{100 * p.mag_magnitude_error_rel:>10.3f}{p.gravity_angle_deg:>12.2f}{p.dip_deg:>9.2f}"
                     f"{move:>10}{gyro:>10}".rstrip())
    return lines


def _check_line(c: LimitCheck, prefix: str = "") -> str:
    """A failed check with its value, window and unit, or an unmade one with why; "" for a passed one."""
    value = "n/a" if c.value is None else f"{c.value:.6g}"
    window = f"{'' if c.low is None else f'{c.low:g}'}..{'' if c.high is None else f'{c.high:g}'}"
    if c.passed is False:
        why = f" ({c.detail})" if c.value is None and c.detail else ""  # not measured: say why
        return f"failed {prefix}{c.name}: {value} outside {window} {c.unit}".rstrip() + why
    if c.passed is None:
        return f"not checked {prefix}{c.name}: {c.detail or 'no data'}"
    return ""


def record_lines(record: CalibrationRecord, path: str = "") -> list[str]:
    """``linecal results show``'s text of a record (``path``: where it is stored, if known): the verdict, the
    failed checks, each sensor's gain and bias with their sds and residuals, and the verification."""
    lines: list[str] = []
    lines.append(f"unit {record.unit_serial}: {record.verdict.value}  (station {record.station}, line "
                 f"{record.line}, run {record.run_id}, ended {record.ended_at})")
    if path:
        lines.append(f"record: {path}")
    if record.cycle_s is not None:
        wait = record.verification.fit_wait_s if record.verification is not None else None
        lines.append(f"run: {record.cycle_s:.1f} s on the station's clock" +
                     (f"; it waited {wait:.1f} s (real) for the fit before verifying" if wait is not None else ""))
    failed = record.failed_checks()
    if failed:
        lines.append(f"failed checks: {', '.join(failed)}")
    for c in record.checks:  # unit-level checks: timing, sample period, poses against the gimbal
        line = _check_line(c, "unit.")
        if line:
            lines.append(f"  {'unit':<11}{line}")
    for cal in (record.accel, record.mag, record.gyro):
        if isinstance(cal, SensorCalibration):
            q = cal.quality
            gain = _vector(cal.gain, expanded(q.gain_std))
            lines.append(f"  {cal.sensor.value:<6}{cal.verdict.value:<5} gain {gain} {cal.output_unit} per count "
                         f"(± U, k = {COVERAGE_FACTOR:g})")
            bias = _vector(cal.bias, expanded(q.bias_std))
            lines.append(f"  {'':<11}bias {bias} {cal.output_unit};  residual rms "
                         f"{q.rms:.3g}, max {q.max_abs_residual:.3g} {q.residual_unit} ({q.n_samples} "
                         f"{'samples' if cal.sensor.value == 'gyro' else 'poses'})")
            budget = budget_line(cal)
            if budget:
                lines.append(f"  {'':<11}{budget}")
            for c in cal.checks:
                line = _check_line(c)
                if line:
                    lines.append(f"  {'':<11}{line}")
        else:
            lines.append(f"  {cal.sensor.value:<6}ERROR {cal.reason}")
    if record.verification is not None:
        lines += _verification_lines(record.verification)
    return lines
