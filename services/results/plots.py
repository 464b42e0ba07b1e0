"""Plots of one unit's calibration in the style of the paper's figures 5-9 (PNG, matplotlib Agg).

- accelerometer and magnetometer (figs. 5, 6): calibrated x, y, z per pose; measured vs known magnitude
- each gyro axis (figs. 7-9): calibrated rate, integrated angle against the target, interpolated bias

Every title names the unit's serial and its verdict, the product's limits are drawn where a plot shows the
figure they bound, and every axis says its unit.
"""

from __future__ import annotations

import io
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on a line server

import matplotlib.pyplot as plt
import numpy as np

from shared.datasets import ACCEL_MAG_FILE, COLUMNS, GYRO_FILES, parse_columns
from shared.records import CalibrationRecord, LimitCheck, SensorCalibration
from shared.sensor_model import SensorKind, calibrate

_COLORS = ("tab:red", "tab:green", "tab:blue")


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _gain(cal: SensorCalibration) -> np.ndarray:
    g = np.array([np.nan if v is None else v for v in cal.gain], dtype=float) if cal.model.value == "diagonal" \
        else np.array(cal.gain, dtype=float)
    return g


def _axis_unit(cal: SensorCalibration) -> str:
    """The output unit for an axis label, without its explanation ("field units (1 = ...)")."""
    return cal.output_unit.split(" (")[0]


def _check(cal: SensorCalibration, name: str) -> LimitCheck | None:
    return next((c for c in cal.checks if c.name == name), None)


def _verdict_of(cal: SensorCalibration) -> str:
    failed = [c.name for c in cal.checks if c.failed]
    return cal.verdict.value + (f": failed {', '.join(failed)}" if failed else "")


def field_plot(cal: SensorCalibration, raw: np.ndarray, field: float, title: str, serial: str = "") -> bytes:
    """Fig. 5/6: calibrated x, y, z per pose, and the magnitude against the known field with the residual
    ceiling of the unit's product drawn around it."""
    c = calibrate(raw, _gain(cal), np.array([np.nan if b is None else b for b in cal.bias], dtype=float))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    idx = np.arange(1, len(c) + 1)
    for a, name in enumerate("xyz"):
        top.plot(idx, c[:, a], "o-", ms=3, color=_COLORS[a], label=name)
    top.set_ylabel(f"calibrated ({_axis_unit(cal)})")
    who = f"{serial} " if serial else ""
    top.set_title(f"{who}{title}: calibrated measurements ({_verdict_of(cal)})")
    top.legend(loc="upper right", ncol=3)
    top.grid(alpha=0.3)
    bottom.plot(idx, np.linalg.norm(c, axis=1), "o-", ms=3, color="k", label="measured magnitude")
    bottom.axhline(field, color="tab:orange", ls="--", label=f"known magnitude {field:g}")
    ceiling = _check(cal, "max_abs_residual")
    if ceiling is not None and ceiling.high is not None:
        for sign in (1, -1):
            bottom.axhline(field + sign * ceiling.high, color="tab:red", ls=":", lw=1,
                           label=f"limit: |residual| <= {ceiling.high:g}" if sign == 1 else None)
    bottom.set_xlabel("pose (number, in routine order)")
    bottom.set_ylabel(f"magnitude ({_axis_unit(cal)})")
    bottom.set_title(f"magnitude: residual rms {cal.quality.rms:.3g}, max {cal.quality.max_abs_residual:.3g}")
    bottom.legend(loc="upper right", fontsize=8)
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def gyro_plot(cal: SensorCalibration, raw: np.ndarray, axis: int, period_s: float, target_deg: float,
              serial: str = "") -> bytes:
    """Fig. 7-9: calibrated rate and interpolated bias (eq. 8), and the integrated angle against the target
    with the independent check's window (the angle the accelerometer or magnetometer saw) drawn."""
    gains = _gain(cal)
    k = gains[axis] if gains.ndim == 1 else gains[axis, axis]
    n = len(raw) - 1
    ubar = raw[0] + (np.arange(n + 1)[:, None] / n) * (raw[-1] - raw[0])  # eq. 8
    rate = k * (raw[:, axis] - ubar[:, axis])
    t = np.arange(n + 1) * period_s
    name = "xyz"[axis]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    top.plot(t, rate, color=_COLORS[axis], label="calibrated rate")
    top.plot(t, k * ubar[:, axis], color="tab:purple", ls=":", label="interpolated bias (eq. 8)")
    bias = _check(cal, f"bias_{name}")
    if bias is not None and bias.low is not None and bias.high is not None:
        for v in (bias.low, bias.high):
            top.axhline(v, color="tab:red", ls=":", lw=1,
                        label=f"bias limits {bias.low:g}..{bias.high:g}" if v == bias.low else None)
    top.set_ylabel("rate (deg/s)")
    who = f"{serial} " if serial else ""
    top.set_title(f"{who}gyroscope {name}: gain {k:.6g} deg/s per count ({_verdict_of(cal)})")
    top.legend(loc="best", fontsize=8)
    top.grid(alpha=0.3)
    bottom.plot(t, np.cumsum(rate) * period_s, color="k", label="integrated angle")
    bottom.axhline(target_deg, color="tab:orange", ls="--", label=f"target angle {target_deg:g} deg")
    angle = _check(cal, f"rotation_angle_{name}")
    if angle is not None and angle.low is not None and angle.high is not None:
        for v in (angle.low, angle.high):
            bottom.axhline(target_deg + v, color="tab:red", ls=":", lw=1,
                           label=f"limits of the independent angle {angle.low:+.3g}..{angle.high:+.3g} deg"
                           if v == angle.low else None)
        if angle.value is not None:
            bottom.plot([t[-1]], [target_deg + angle.value], "D", color="tab:red" if angle.failed else "tab:green",
                        label=f"angle seen by the {'magnetometer' if axis == 2 else 'accelerometer'}")
    bottom.set_xlabel("time (s)")
    bottom.set_ylabel("angle (deg)")
    bottom.legend(loc="best", fontsize=8)
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def png_plots(record: CalibrationRecord, files: dict[str, str], accel_field: float,
              mag_field: float) -> dict[str, bytes]:
    """PNG files (name -> bytes) for every sensor that has numbers."""
    out: dict[str, bytes] = {}
    if ACCEL_MAG_FILE in files:
        text = files[ACCEL_MAG_FILE]
        for kind, name, m in ((SensorKind.ACCEL, "accelerometer", accel_field), (SensorKind.MAG, "magnetometer",
                                                                                   mag_field)):
            cal = getattr(record, kind.value)
            if isinstance(cal, SensorCalibration):
                raw = parse_columns(text, COLUMNS[kind], ACCEL_MAG_FILE)
                out[f"{kind.value}.png"] = field_plot(cal, raw, m, name, record.unit_serial)
    gyro = record.gyro
    if isinstance(gyro, SensorCalibration):
        for axis, name in GYRO_FILES.items():
            k = gyro.gain[axis] if gyro.model.value == "diagonal" else gyro.gain[axis][axis]  # type: ignore[index]
            if name in files and k is not None:
                raw = parse_columns(files[name], COLUMNS[SensorKind.GYRO], name)
                period = float(np.diff(parse_columns(files[name], ("t_s",), name)[:2, 0])[0])
                target = float(parse_columns(files[name], ("target_deg",), name)[0, 0])
                out[f"gyro{'XYZ'[axis]}.png"] = gyro_plot(gyro, raw, axis, period, target, record.unit_serial)
    return out

