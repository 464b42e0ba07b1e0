"""``linecal fit``: the report's MATLAB functions (calibrateAccelMag, calibrateGyro) as a command on files.

Exit status: 0 PASS, 1 FAIL (the fit worked, a limit or check was not met), 2 refused or invalid input
(reason on stderr), 3 UNRATED (fitted and every check met, but no product limits were given: ``--limits``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shared.errors import ConfigError, LinecalError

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
        p.set_defaults(handler=_json_errors(_run_field))
    g = kinds.add_parser("gyro", help="eq. 7-8 on rotation datasets (columns gx,gy,gz)")
    g.add_argument("file", type=Path, nargs="?", help="one rotation dataset (with --axis)")
    g.add_argument("--axis", choices=sorted(_AXES), help="the axis FILE rotates about")
    for a in _AXES:
        g.add_argument(f"--{a}", type=Path, metavar="FILE", dest=f"file_{a}", help=f"rotation about {a}")
    g.add_argument("--angle-deg", type=float, default=180.0,
                   help="known rotation angle r, signed by the rotation direction (default 180)")
    g.add_argument("--accel-mag", type=Path, metavar="FILE",
                   help="the unit's static poses (accelMagData.csv; default: that file beside the gyro files): its "
                        "accelerometer and magnetometer calibrations measure the angle each rotation really turned, "
                        "which eq. 7 then uses instead of --angle-deg")
    g.add_argument("--gravity", type=float, default=9.8, help="gravity for the --accel-mag fit (default 9.8)")
    g.add_argument("--angle-sd-deg", type=float, default=0.3,
                   help="the rig's accuracy of --angle-deg where no field can measure the turn (default 0.3)")
    g.add_argument("--period-s", type=float,
                   help="sampling period T in seconds (default: from the file's t_s column; refused if the two "
                        "disagree by more than 1 %%)")
    _common(g)
    g.set_defaults(handler=_json_errors(_run_gyro))


def _json_errors(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """With --json, a refusal before any fit (an empty file, a missing column, a bad option) is a JSON object
    ``{"error": ...}`` on stdout too, so that a reader of stdout always gets one object; the line on stderr
    and exit 2 are ``linecal``'s."""

    def handler(args: argparse.Namespace) -> int:
        try:
            return run(args)
        except LinecalError as exc:
            if args.json:
                print(json.dumps({"error": str(exc)}))
            raise

    return handler


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=("diagonal", "full"), default="diagonal",
                   help="diagonal gain (eq. 4) or full 3x3 gain with cross-axis terms")
    p.add_argument("--range", dest="raw_range", metavar="LOW:HIGH",
                   help="ADC rails in raw counts; samples at a rail are refused as saturated")
    p.add_argument("--limits", type=Path, metavar="PRODUCT.toml",
                   help="product file of PASS/FAIL limits (see shared/products/); without it the verdict is UNRATED")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _product(path: Path | None) -> Any:
    from shared.product import load_product

    return None if path is None else load_product(path)


def _raw_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        low, high = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError(f"--range {text!r}: expected LOW:HIGH in raw counts, e.g. -32768:32767") from None
    if not low < high:
        raise ConfigError(f"--range {text!r}: LOW must be below HIGH, e.g. -32768:32767")
    return low, high


def _rated(result: Any, sensor_limits: Any, extra: list[Any] | None = None) -> Any:
    from shared.limits import rate
    from shared.records import SensorCalibration

    return rate(result, sensor_limits, extra or []) if isinstance(result, SensorCalibration) else result


def _run_field(args: argparse.Namespace) -> int:
    from services.calibration.field import FieldFitter, FieldJob
    from shared.datasets import COLUMNS, read_columns
    from shared.limits import Limits
    from shared.sensor_model import GainModel, SensorKind

    if not (math.isfinite(args.field) and args.field > 0):
        raise ConfigError(f"--field {args.field:g}: the field magnitude m of eq. 5 must be a positive number "
                          "(local gravity in m/s^2 for the accelerometer, e.g. 9.81; 1 for the magnetometer)")
    kind = SensorKind(args.sensor)
    product = _product(args.limits)
    raw = read_columns(args.file, COLUMNS[kind])
    job = FieldJob(kind, raw, field=args.field, model=GainModel(args.model), raw_range=_raw_range(args.raw_range))
    limits = product.limits() if product is not None else Limits()
    return _report(_rated(FieldFitter().fit([job])[0], limits.sensor(kind)), args.json, product)


def _period(path: Path, t_s: Any, given: float | None) -> float:
    """Eq. 7's ``T``: ``--period-s``, checked against the file's ``t_s`` column when it has one."""
    import numpy as np

    from_file = None
    if t_s is not None and len(t_s) > 2:
        steps = np.diff(np.asarray(t_s, dtype=float))
        from_file = float(np.median(steps))
        if not (math.isfinite(from_file) and from_file > 0):
            raise ConfigError(f"{path}: the t_s column does not increase; expected times in seconds")
    if given is None:
        if from_file is None:
            raise ConfigError(f"{path} has no t_s column: give the sampling period with --period-s")
        return from_file
    if not (math.isfinite(given) and given > 0):
        raise ConfigError(f"--period-s {given:g}: expected a positive sampling period in seconds")
    if from_file is not None and abs(given / from_file - 1) > 0.01:
        raise ConfigError(f"--period-s {given:g} disagrees with the t_s column of {path} ({from_file:.9g} s "
                          f"between samples, {abs(given / from_file - 1) * 100:.1f} % apart); a wrong T scales "
                          "every gain. Drop --period-s to use the file's, or check the file.")
    return given


def _field_calibrations(args: argparse.Namespace, first: Path) -> tuple[Any, Any, str]:
    """The accelerometer's and magnetometer's calibrations that measure each rotation's real turn: fitted
    from ``--accel-mag`` (or the unit's accelMagData.csv beside the gyro files), each with the full model
    where its poses excite it, else the diagonal one; ``(None, None, why)`` without such a file."""
    import numpy as np

    from services.calibration.field import FieldFitter, FieldJob
    from services.calibration.turn import FieldCalibration
    from shared.calibration import gain_and_bias
    from shared.datasets import ACCEL_MAG_FILE, COLUMNS, read_columns
    from shared.records import SensorCalibration
    from shared.sensor_model import GainModel, SensorKind

    path = args.accel_mag
    if path is None:
        beside = first.parent / ACCEL_MAG_FILE
        if not beside.exists():
            return None, None, f"no --accel-mag and no {ACCEL_MAG_FILE} beside the gyro files"
        path = beside
    cals: list[Any] = []
    for kind, m in ((SensorKind.ACCEL, args.gravity), (SensorKind.MAG, 1.0)):
        raw = read_columns(path, COLUMNS[kind])
        fitter = FieldFitter()
        for model in (GainModel.FULL, GainModel.DIAGONAL):
            (got,) = fitter.fit_outcomes([FieldJob(kind, np.asarray(raw, dtype=float), field=m, model=model)])
            if isinstance(got.result, SensorCalibration) and got.direction_cov is not None:
                K, b = gain_and_bias(got.result)
                cals.append(FieldCalibration(K, b, model, got.direction_cov))
                break
        else:
            cals.append(None)
    return cals[0], cals[1], f"the turns measured with the calibrations fitted from {path}"


def _run_gyro(args: argparse.Namespace) -> int:
    import numpy as np

    from services.calibration.evidence import rotation_checks
    from services.calibration.gyro import GyroFitter, GyroJob, rate_noise
    from services.calibration.rotations import RigAccuracy, eq7_rotations
    from shared.datasets import COLUMNS, read_optional_columns
    from shared.limits import Limits
    from shared.sensor_model import GainModel, SensorKind
    from shared.unit_dataset import GyroDataset

    files: dict[int, Path] = {ax: f for a, ax in _AXES.items() if (f := getattr(args, f"file_{a}"))}
    if args.file is not None:
        if args.axis is None:
            raise ConfigError("a single gyro FILE needs --axis x|y|z: the axis it rotates about")
        files[_AXES[args.axis]] = args.file
    if not files:
        raise ConfigError("no gyro dataset given: pass FILE --axis A, or --x/--y/--z FILE")
    if not (math.isfinite(args.angle_deg) and args.angle_deg != 0):
        raise ConfigError(f"--angle-deg {args.angle_deg:g}: expected the non-zero angle the rotation turned")
    product = _product(args.limits)
    limits = product.limits() if product is not None else Limits()
    datasets: dict[int, GyroDataset] = {}
    for ax, f in files.items():
        table = read_optional_columns(f, COLUMNS[SensorKind.GYRO],
                                      ("t_s", "n_averaged", "ax", "ay", "az", "mx", "my", "mz"))
        gyro = np.column_stack([table[c] for c in COLUMNS[SensorKind.GYRO]])
        counts = table.get("n_averaged")
        still = (int(counts[0]), int(counts[-1])) if counts is not None and counts[0] > 1 else None
        names = ("ax", "ay", "az", "mx", "my", "mz")
        field_rows = np.column_stack([table[c] for c in names]) if all(c in table for c in names) else None
        datasets[ax] = GyroDataset(axis=ax, raw=gyro, angle_deg=args.angle_deg,
                                   period_s=_period(f, table.get("t_s"), args.period_s), noise_sd=rate_noise(gyro),
                                   field_raw=field_rows, still_counts=still)
    accel, mag, source = _field_calibrations(args, next(iter(files.values())))
    rotations, turns = eq7_rotations(datasets, accel, mag, RigAccuracy(args.angle_sd_deg, args.angle_sd_deg))
    job = GyroJob(rotations, model=GainModel(args.model), raw_range=_raw_range(args.raw_range))
    result = GyroFitter().fit([job])[0]
    checks = rotation_checks(turns, {a: d.angle_deg for a, d in datasets.items()}, limits.checks)
    if accel is None:
        source = f"{source}: the turns measured from the field's trace alone, less precisely"
    result = result if not hasattr(result, "quality") else result.model_copy(
        update={"quality": result.quality.model_copy(update={"note": f"{result.quality.note}; {source}"})})
    return _report(_rated(result, limits.gyro, checks), args.json, product)


def _report(result: Any, as_json: bool, product: Any) -> int:
    from shared.records import COVERAGE_FACTOR, FitFailure, Verdict, nan_to_none

    if isinstance(result, FitFailure):
        if as_json:
            print(json.dumps({"sensor": result.sensor.value, "model": result.model.value,
                              "status": "refused", "verdict": "ERROR", "reason": result.reason}))
        print(f"refused: {result.reason}", file=sys.stderr)
        return 2
    q = result.quality
    verdict = result.verdict if product is not None or result.verdict is not Verdict.PASS else Verdict.UNRATED
    if as_json:
        doc = {
            "sensor": result.sensor.value, "model": result.model.value,
            "gain": nan_to_none(result.gain), "bias": nan_to_none(result.bias),
            "bias_raw": nan_to_none(result.bias_raw),
            "output_unit": result.output_unit,
            "rms": q.rms, "max_abs_residual": q.max_abs_residual, "residual_unit": q.residual_unit,
            "gain_std": nan_to_none(q.gain_std), "bias_std": nan_to_none(q.bias_std),
            "coverage_factor": COVERAGE_FACTOR,
            "uncertainty_budget": [t.model_dump() for t in q.uncertainty_budget],
            "status": q.solver_status, "iterations": q.iterations, "n_samples": q.n_samples,
            "verdict": verdict.value, "checks": [c.model_dump() for c in result.checks],
            "product": product.name if product is not None else None,
            "product_hash": product.digest() if product is not None else None,
            "note": _note(q.note),
        }
        print(json.dumps(doc))
    else:
        print(_table(result, verdict, product))
    return {Verdict.PASS: 0, Verdict.FAIL: 1, Verdict.UNRATED: 3}.get(verdict, 2)


def _fmt(v: Any, missing: str = "-") -> str:
    return missing if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}"


#: What the fit's numbers are in, short enough for a column header (OUTPUT_UNITS says the magnetometer's
#: in full: 1 is the local field magnitude).
_SHORT_UNITS = {"accel": "m/s^2", "mag": "field", "gyro": "deg/s"}
#: Said for a figure the fit could not estimate (JSON null), e.g. the gyro bias sd.
NOT_MEASURED = "not measured"


def _note(note: str) -> str:
    """The fit's note in the words of the output: the numbers it calls NaN are null in JSON, "-" nowhere."""
    return note.replace("(NaN)", f"({NOT_MEASURED})")


def _table(result: Any, verdict: Any, product: Any) -> str:
    from shared.records import COVERAGE_FACTOR

    q = result.quality
    against = f"against product {product.name}" if product is not None else \
        "no product limits given (--limits PRODUCT.toml), so not a PASS"
    lines = [f"{result.sensor.value} calibration, {result.model.value} model: {verdict.value} ({against})"]
    unit = _SHORT_UNITS.get(result.sensor.value, result.output_unit)
    header = ["axis", f"gain ({unit}/count)", f"U ({unit}/count)", f"bias ({unit})", f"U ({unit})",
              "bias raw (counts)"]
    rows = []

    def U(u: Any) -> Any:  # the expanded uncertainty, k = 2, as a certificate states it
        return None if u is None else COVERAGE_FACTOR * u

    for a, axis in enumerate("xyz"):
        gain = result.gain[a][a] if result.model.value == "full" else result.gain[a]
        gsd = q.gain_std[a][a] if result.model.value == "full" else q.gain_std[a]
        rows.append([axis, _fmt(gain), _fmt(U(gsd), NOT_MEASURED), _fmt(result.bias[a]),
                     _fmt(U(q.bias_std[a]), NOT_MEASURED), _fmt(result.bias_raw[a])])
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]
    for r in (header, *rows):
        lines.append("  " + r[0].ljust(widths[0]) + "".join(c.rjust(w + 2) for c, w in
                                                         zip(r[1:], widths[1:], strict=True)))
    if result.sensor.value == "mag":
        lines.append(f"  field: {result.output_unit}")
    if result.model.value == "full":
        lines.append("  gain matrix: " + "; ".join(" ".join(_fmt(v) for v in row) for row in result.gain))
    solver = "solved exactly" if q.solver_status == "closed_form" else \
        f"Ipopt {q.solver_status} in {q.iterations} iteration(s)"
    lines.append(f"  residual rms {_fmt(q.rms)}, max {_fmt(q.max_abs_residual)} {q.residual_unit}; "
                 f"{q.n_samples} samples; {solver}")
    if q.uncertainty_budget:
        from services.results.record_text import budget_line

        lines.append(f"  U = {COVERAGE_FACTOR:g}u; {budget_line(result)}")
    for c in result.checks:
        if c.name.startswith("rotation_angle") or c.failed or c.passed is None:
            state = {True: "ok  ", False: "FAIL", None: "not done"}[c.passed]
            limits = f" in [{_fmt(c.low)}, {_fmt(c.high)}]" if c.passed is not None else ""
            detail = f": {c.detail}" if c.detail else ""
            lines.append(f"  {state} {c.name} = {_fmt(c.value)} {c.unit}{limits}{detail}")
    if q.note:
        lines.append(f"  note: {_note(q.note)}")
    return "\n".join(lines)
