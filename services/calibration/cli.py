"""``linecal fit``: the report's MATLAB functions (calibrateAccelMag, calibrateGyro) as a command on files.

Exit status: 0 PASS, 1 FAIL (the fit worked, a limit was not met), 2 refused or failed (reason on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

from shared.errors import ConfigError

_AXES = {"x": 0, "y": 1, "z": 2}


def register(sub: Any) -> None:
    fit = sub.add_parser("fit", help="fit a sensor's gain and bias from dataset files (CSV)")
    kinds = fit.add_subparsers(dest="sensor", required=True, metavar="SENSOR")
    for kind, default_field, cols in (("accel", 9.8, "ax,ay,az"), ("mag", 1.0, "mx,my,mz")):
        p = kinds.add_parser(kind, help=f"eq. 5-6 on static poses (columns {cols})")
        p.add_argument("file", type=Path, help=f"CSV with a header row and columns {cols}, one row per pose")
        p.add_argument("--field", type=float, default=default_field,
                       help=f"field magnitude m of eq. 5 (default {default_field:g})")
        _common(p)
        p.set_defaults(handler=_run_field)
    g = kinds.add_parser("gyro", help="eq. 7-8 on rotation datasets (columns gx,gy,gz)")
    g.add_argument("file", type=Path, nargs="?", help="one rotation dataset (with --axis)")
    g.add_argument("--axis", choices=sorted(_AXES), help="the axis FILE rotates about")
    for a in _AXES:
        g.add_argument(f"--{a}", type=Path, metavar="FILE", dest=f"file_{a}", help=f"rotation about {a}")
    g.add_argument("--angle-deg", type=float, default=180.0,
                   help="known rotation angle r, signed by the rotation direction (default 180)")
    g.add_argument("--period-s", type=float, required=True, help="sampling period T in seconds")
    _common(g)
    g.set_defaults(handler=_run_gyro)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=("diagonal", "full"), default="diagonal",
                   help="diagonal gain (eq. 4) or full 3x3 gain with cross-axis terms")
    p.add_argument("--range", dest="raw_range", metavar="LOW:HIGH",
                   help="ADC rails in raw counts; samples at a rail are refused as saturated")
    p.add_argument("--limits", type=Path, help="TOML file of PASS/FAIL limits ([accel], [mag], [gyro])")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _limits(path: Path | None) -> Any:
    from pydantic import ValidationError

    from shared.limits import Limits

    if path is None:
        return Limits()
    try:
        return Limits.model_validate(tomllib.loads(path.read_text(encoding="utf-8")))
    except (OSError, tomllib.TOMLDecodeError, ValidationError) as exc:
        raise ConfigError(f"limits file {path}: {exc}") from exc


def _raw_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        low, high = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError(f"--range {text!r}: expected LOW:HIGH in raw counts, e.g. -32768:32767") from None
    return low, high


def _run_field(args: argparse.Namespace) -> int:
    from services.calibration.field import FieldFitter, FieldJob
    from shared.datasets import COLUMNS, read_columns
    from shared.sensor_model import GainModel, SensorKind

    kind = SensorKind(args.sensor)
    raw = read_columns(args.file, COLUMNS[kind])
    job = FieldJob(kind, raw, field=args.field, model=GainModel(args.model), raw_range=_raw_range(args.raw_range))
    return _report(FieldFitter(_limits(args.limits)).fit([job])[0], args.json)


def _run_gyro(args: argparse.Namespace) -> int:
    from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
    from shared.datasets import COLUMNS, read_columns
    from shared.sensor_model import GainModel, SensorKind

    files: dict[int, Path] = {ax: f for a, ax in _AXES.items() if (f := getattr(args, f"file_{a}"))}
    if args.file is not None:
        if args.axis is None:
            raise ConfigError("a single gyro FILE needs --axis x|y|z: the axis it rotates about")
        files[_AXES[args.axis]] = args.file
    if not files:
        raise ConfigError("no gyro dataset given: pass FILE --axis A, or --x/--y/--z FILE")
    rotations = {
        ax: GyroRotation(read_columns(f, COLUMNS[SensorKind.GYRO]), args.angle_deg, args.period_s)
        for ax, f in files.items()
    }
    job = GyroJob(rotations, model=GainModel(args.model), raw_range=_raw_range(args.raw_range))
    return _report(GyroFitter(_limits(args.limits)).fit([job])[0], args.json)


def _report(result: Any, as_json: bool) -> int:
    from shared.records import FitFailure, nan_to_none

    if isinstance(result, FitFailure):
        if as_json:
            print(json.dumps({"sensor": result.sensor.value, "model": result.model.value,
                              "status": "refused", "verdict": "ERROR", "reason": result.reason}))
        print(f"refused: {result.reason}", file=sys.stderr)
        return 2
    q = result.quality
    if as_json:
        doc = {
            "sensor": result.sensor.value, "model": result.model.value,
            "gain": nan_to_none(result.gain), "bias": nan_to_none(result.bias),
            "bias_raw": nan_to_none(result.bias_raw),
            "output_unit": result.output_unit,
            "rms": q.rms, "max_abs_residual": q.max_abs_residual, "residual_unit": q.residual_unit,
            "gain_std": nan_to_none(q.gain_std), "bias_std": nan_to_none(q.bias_std),
            "status": q.solver_status, "iterations": q.iterations, "n_samples": q.n_samples,
            "verdict": result.verdict.value, "checks": [c.model_dump() for c in result.checks],
            "note": q.note,
        }
        print(json.dumps(doc))
    else:
        print(_table(result))
    return 0 if result.verdict.value == "PASS" else 1


def _fmt(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}"


def _table(result: Any) -> str:
    q = result.quality
    lines = [f"{result.sensor.value} calibration, {result.model.value} model: {result.verdict.value}"]
    lines.append(f"  {'axis':<5}{'gain':>14}{'gain sd':>12}{'bias':>14}{'bias sd':>12}{'bias raw':>14}")
    for a, axis in enumerate("xyz"):
        gain = result.gain[a][a] if result.model.value == "full" else result.gain[a]
        gsd = q.gain_std[a][a] if result.model.value == "full" else q.gain_std[a]
        lines.append(
            f"  {axis:<5}{_fmt(gain):>14}{_fmt(gsd):>12}{_fmt(result.bias[a]):>14}"
            f"{_fmt(q.bias_std[a]):>12}{_fmt(result.bias_raw[a]):>14}"
        )
    if result.model.value == "full":
        lines.append("  gain matrix: " + "; ".join(" ".join(_fmt(v) for v in row) for row in result.gain))
    lines.append(f"  residual rms {_fmt(q.rms)}, max {_fmt(q.max_abs_residual)} {q.residual_unit}; "
                 f"{q.n_samples} samples; Ipopt {q.solver_status} in {q.iterations} iteration(s)")
    for c in result.checks:
        if not c.passed:
            lines.append(f"  FAIL {c.name} = {_fmt(c.value)} outside [{_fmt(c.low)}, {_fmt(c.high)}]")
    if q.note:
        lines.append(f"  note: {q.note}")
    return "\n".join(lines)
