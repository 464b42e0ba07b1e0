"""Plots of one unit's calibration in the style of the report's figures 5-9 (PNG, matplotlib Agg).

- accelerometer and magnetometer (figs. 5, 6): calibrated x, y, z per pose; measured vs known magnitude
- each gyro axis (figs. 7-9): calibrated rate, integrated angle against the target, interpolated bias
"""

from __future__ import annotations

import io
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on a line server

import matplotlib.pyplot as plt
import numpy as np

from shared.datasets import ACCEL_MAG_FILE, COLUMNS, GYRO_FILES, parse_columns
from shared.records import CalibrationRecord, SensorCalibration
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


def field_plot(cal: SensorCalibration, raw: np.ndarray, field: float, title: str) -> bytes:
    c = calibrate(raw, _gain(cal), np.array([np.nan if b is None else b for b in cal.bias], dtype=float))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    idx = np.arange(1, len(c) + 1)
    for a, name in enumerate("xyz"):
        top.plot(idx, c[:, a], "o-", ms=3, color=_COLORS[a], label=name)
    top.set_ylabel(cal.output_unit)
    top.set_title(f"{title}: calibrated measurements ({cal.verdict.value})")
    top.legend(loc="upper right", ncol=3)
    top.grid(alpha=0.3)
    bottom.plot(idx, np.linalg.norm(c, axis=1), "o-", ms=3, color="k", label="measured magnitude")
    bottom.axhline(field, color="tab:orange", ls="--", label=f"known magnitude {field:g}")
    bottom.set_xlabel("orientation")
    bottom.set_ylabel(cal.output_unit)
    bottom.set_title(f"magnitude: residual rms {cal.quality.rms:.3g}, max {cal.quality.max_abs_residual:.3g}")
    bottom.legend(loc="upper right")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def gyro_plot(cal: SensorCalibration, raw: np.ndarray, axis: int, period_s: float, target_deg: float) -> bytes:
    gains = _gain(cal)
    k = gains[axis] if gains.ndim == 1 else gains[axis, axis]
    n = len(raw) - 1
    ubar = raw[0] + (np.arange(n + 1)[:, None] / n) * (raw[-1] - raw[0])  # eq. 8
    rate = k * (raw[:, axis] - ubar[:, axis])
    t = np.arange(n + 1) * period_s
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(t, rate, color=_COLORS[axis], label="calibrated rate (deg/s)")
    ax.plot(t, np.cumsum(rate) * period_s, color="k", label="integrated angle (deg)")
    ax.axhline(target_deg, color="tab:orange", ls="--", label=f"target angle {target_deg:g} deg")
    ax.plot(t, k * ubar[:, axis], color="tab:purple", ls=":", label="interpolated bias (deg/s)")
    ax.set_xlabel("time (s)")
    ax.set_title(f"gyroscope {'xyz'[axis]}: gain {k:.6g} deg/s per count ({cal.verdict.value})")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def unit_plots(record: CalibrationRecord, files: dict[str, str], accel_field: float,
               mag_field: float) -> dict[str, bytes]:
    """PNG files (name -> bytes) for every sensor that has numbers."""
    out: dict[str, bytes] = {}
    if ACCEL_MAG_FILE in files:
        text = files[ACCEL_MAG_FILE]
        for kind, name, m in ((SensorKind.ACCEL, "accelerometer", accel_field), (SensorKind.MAG, "magnetometer",
                                                                                   mag_field)):
            cal = getattr(record, kind.value)
            if isinstance(cal, SensorCalibration):
                out[f"{kind.value}.png"] = field_plot(cal, parse_columns(text, COLUMNS[kind], ACCEL_MAG_FILE), m, name)
    gyro = record.gyro
    if isinstance(gyro, SensorCalibration):
        for axis, name in GYRO_FILES.items():
            k = gyro.gain[axis] if gyro.model.value == "diagonal" else gyro.gain[axis][axis]  # type: ignore[index]
            if name in files and k is not None:
                raw = parse_columns(files[name], COLUMNS[SensorKind.GYRO], name)
                period = float(np.diff(parse_columns(files[name], ("t_s",), name)[:2, 0])[0])
                target = float(parse_columns(files[name], ("target_deg",), name)[0, 0])
                out[f"gyro{'XYZ'[axis]}.png"] = gyro_plot(gyro, raw, axis, period, target)
    return out

