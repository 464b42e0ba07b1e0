"""``linecal routine check``: a routine against a gimbal's limits, with its predicted accuracy and cycle time;
``linecal routine design``: the shortest routine a station and a product allow (``linecal.routine_design``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from linecal.routine_check import group_problems, routine_prediction, servo_timing
from shared.errors import ConfigError

#: Exit code of a routine that cannot run (bad options exit 2 as well, as everywhere in linecal).
EXIT_REFUSED = 2


def register(sub: Any) -> None:
    rt = sub.add_parser("routine", help="calibration routine files")
    racts = rt.add_subparsers(dest="action", required=True, metavar="ACTION")
    ck = racts.add_parser("check", help="validate a routine against the gimbal limits and predict its accuracy "
                                         "and cycle time",
                          epilog=f"exit codes: 0 the routine can run, {EXIT_REFUSED} it cannot (its problems are "
                                 "listed first: poses outside an axis range, a rotation that does not turn, too "
                                 "little coverage) or bad options")
    ck.add_argument("file", type=Path, nargs="?", help="routine TOML (default: the station's, else the report's)")
    ck.add_argument("--config", type=Path, help="station file: gimbal limits and speeds, slots, noise, site, product")
    ck.add_argument("--product", type=Path, help="product TOML: nominal gains and the sd ceilings the prediction "
                                                 "is compared with (default: the station's product_file)")
    ck.add_argument("--site", metavar="LAT[,LON[,ALT_M[,DATE]]]",
                    help="the site: latitude and longitude (deg, east positive), height (m), date (YYYY-MM-DD) for "
                         "its gravity (WGS84) and magnetic field (WMM); default: the station's [site], else 9.81 "
                         "m/s^2 and a 70 deg inclination")
    ck.add_argument("--compare", type=Path, metavar="OTHER.toml", help="a second routine, shown side by side")
    ck.add_argument("--json", action="store_true")
    ck.set_defaults(handler=_run_routine_check)
    dz = racts.add_parser("design", help="design the shortest routine whose every parameter the product's ceilings "
                                         "hold, for a station's servos, speeds, noise and site",
                          epilog="writes the routine (--out, else to stdout) and says what bounds its cycle: the "
                                 "binding parameter and the longest move; exit 2 if no design meets the ceilings")
    dz.add_argument("--config", type=Path, required=True,
                    help="station file: gimbal limits and speeds, slots, noise, site, product, [simulator] servos")
    dz.add_argument("--product", type=Path, help="product TOML whose ceilings the design holds (default: the "
                                                 "station's product_file)")
    dz.add_argument("--site", metavar="LAT[,LON[,ALT_M[,DATE]]]", help="the site (as routine check; default: the "
                                                                        "station's [site])")
    dz.add_argument("--margin", type=float, default=0.8,
                    help="every parameter's U = 2u within MARGIN x its ceiling (default 0.8)")
    dz.add_argument("--name", default="designed", help="the routine's name (default: designed)")
    dz.add_argument("--min-dwell-s", type=float, help="shortest dwell of a static pose (default 0.25)")
    dz.add_argument("--min-still-s", type=float, help="shortest still window of a rotation (default 0.25)")
    dz.add_argument("--min-dof", type=int, help="residual degrees of freedom of each field fit (default 6)")
    dz.add_argument("--verify-poses", type=int, help="verification poses, 2 to 4 (default 4: a move on each axis)")
    dz.add_argument("--note", default="", help="a paragraph for the top of the file (why this margin, say)")
    dz.add_argument("--out", type=Path, help="where to write the routine TOML (default: stdout)")
    dz.add_argument("--json", action="store_true", help="the design's figures as JSON on stdout")
    dz.set_defaults(handler=_run_routine_design)


def parse_site(text: str) -> Any:
    """``LAT[,LON[,ALT_M[,DATE]]]`` (``--site``) as a ``Site``."""
    import datetime as dt

    from pydantic import ValidationError

    from shared.site import Site

    parts = [p.strip() for p in text.split(",")]
    keys = ("latitude_deg", "longitude_deg", "altitude_m", "date")
    if not 1 <= len(parts) <= 4 or not all(parts):
        raise ConfigError(f"--site {text!r}: expected LAT[,LON[,ALT_M[,DATE]]], e.g. 51.48,-0.01,45,2026-06-01")
    try:
        values: dict[str, Any] = {k: float(v) for k, v in zip(keys[:3], parts[:3], strict=False)}
        if len(parts) == 4:
            values["date"] = dt.date.fromisoformat(parts[3])
        return Site(**values)
    except (ValueError, ValidationError) as exc:
        detail = exc.errors()[0]["msg"] if isinstance(exc, ValidationError) else str(exc)
        raise ConfigError(f"--site {text!r}: {detail}; expected LAT[,LON[,ALT_M[,DATE]]] with latitude -90..90, "
                          "longitude -180..180, height in m and an ISO date") from exc


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def _print_predictions(reports: list[dict[str, Any]]) -> None:
    for r in reports:  # first, so that a bad routine is not taken for a good one
        for problem in group_problems(r["problems"]):
            print(f"problem in {r['routine']}: {problem}")
    rows: list[tuple[str, list[str]]] = [
        ("static poses (of eq. 6)", [str(r["static_poses"]) for r in reports]),
        ("gyro rotations", [str(r["rotations"]) for r in reports]),
        ("cycle time (s)", [f"{r['cycle_s']:.0f}" for r in reports]),
        ("verification (poses, s)", [f"{r['verify_poses']}, {r['verify_s']:.0f} (+ the fit's wait)" if r["verify_poses"]
                                     else "none" for r in reports]),
        ("units per hour per gimbal", [f"{r['units_per_hour']:.0f} (slots: {r['slots']})" if r["units_per_hour"]
                                       else "-" for r in reports]),
    ]
    units = {"accel": ("m/s^2", "m/s^2 per count"), "mag": ("field", "field per count"),
             "gyro": ("deg/s", "deg/s per count")}
    for kind in ("accel", "mag", "gyro"):
        rows.append((f"{kind} gain u (relative, x y z)",
                     [" ".join(_fmt(v, 2) for v in r["predicted_u"][kind]["gain_rel"]) for r in reports]))
        rows.append((f"{kind} bias u ({units[kind][0]}, x y z)",
                     [" ".join(_fmt(v, 2) for v in r["predicted_u"][kind]["bias"]) for r in reports]))
        rows.append((f"{kind} gain u's largest term", [_largest_term(r["predicted_budget"][kind]) for r in reports]))
    if any(r["worst"] for r in reports):
        rows.append(("worst against the product", [
            f"{w['parameter']} u {w['ratio']:.2f}x its U ceiling" if (w := r["worst"]) else "-" for r in reports]))
    width = max(len(n) for n, _ in rows)
    cols = [max(len(r["routine"]), *(len(v[i]) for _, v in rows)) for i, r in enumerate(reports)]
    print(" " * width + "  " + "  ".join(r["routine"].ljust(c) for r, c in zip(reports, cols, strict=True)))
    for name, values in rows:
        print(name.ljust(width) + "  " + "  ".join(v.ljust(c) for v, c in zip(values, cols, strict=True)))
    for r in reports:
        where = (f"site {r['site']['latitude_deg']:g} deg, {r['gravity_mps2']:.4f} m/s^2, inclination "
                 f"{r['inclination_deg']:.1f} deg" if r["site"] else
                 f"no site: {r['gravity_mps2']:g} m/s^2, inclination {r['inclination_deg']:g} deg")
        print(f"{r['routine']}: {where}; the line's models (full 3x3) and budget (u, k = 1; a product's ceilings "
              "hold U = 2u); the unit's own misfit and bias drift are not predicted")
        for sensor, why in r["refused"].items():
            print(f"  refused: {sensor}: {why}")
        for note in r["excitation"]:
            print(f"  poorly excited: {note}")


def _largest_term(terms: dict[str, dict[str, list[float | None]]]) -> str:
    """The budget term with the largest relative gain uncertainty, and its size."""
    sized = [(max((v for v in t["gain_rel"] if v is not None), default=0.0), name) for name, t in terms.items()]
    if not sized:
        return "-"
    size, name = max(sized)
    return f"{name} {size:.2g}"


def _run_routine_check(args: argparse.Namespace) -> int:
    from shared.product import load_product
    from stations.config import load_station
    from stations.gimbal import GimbalConfig
    from stations.routine import SensorNoise, default_routine, load_routine

    cfg = load_station(args.config) if args.config else None
    routine = load_routine(args.file) if args.file else (cfg.routine() if cfg is not None else default_routine())
    gimbal = cfg.gimbal if cfg is not None else GimbalConfig()
    noise = cfg.noise if cfg is not None else SensorNoise()
    site = parse_site(args.site) if args.site else (cfg.site if cfg is not None else None)
    product_path = args.product or (cfg.product_file if cfg is not None else None)
    product = load_product(product_path) if product_path else None
    slots = len(cfg.slots) if cfg is not None else 1
    servos = servo_timing(cfg)
    reports = [routine_prediction(routine, gimbal, noise, site, product, slots, servos)]
    if args.compare:
        reports.append(routine_prediction(load_routine(args.compare), gimbal, noise, site, product, slots, servos))
    if args.json:
        doc = reports[0] | ({"compare": reports[1]} if len(reports) > 1 else {})
        print(json.dumps(doc))
    else:
        _print_predictions(reports)
    bad = [r["routine"] for r in reports if r["problems"]]
    if bad:
        print(f"linecal routine check: routine {' and '.join(bad)} cannot run on this gimbal (problems "
              f"{'in the JSON' if args.json else 'listed first'}); fix them before a station uses it",
              file=sys.stderr)
        return EXIT_REFUSED
    return 0


def _run_routine_design(args: argparse.Namespace) -> int:
    from linecal.design_model import DesignInputs, DesignOptions
    from linecal.design_report import design_header, step_notes
    from linecal.routine_design import design_routine
    from shared.product import load_product
    from stations.config import load_station
    from stations.routine_file import routine_toml

    cfg = load_station(args.config)
    product_path = args.product or cfg.product_file
    if product_path is None:
        raise ConfigError("linecal routine design needs a product whose ceilings the routine holds: --product, or "
                          "the station's product_file")
    product = load_product(product_path)
    site = parse_site(args.site) if args.site else cfg.site
    given = {"margin": args.margin, "name": args.name, "min_dwell_s": args.min_dwell_s,
             "min_still_s": args.min_still_s, "min_dof": args.min_dof, "verify_poses": args.verify_poses}
    try:
        options = DesignOptions(**{k: v for k, v in given.items() if v is not None})
    except ValueError as exc:
        raise ConfigError(f"linecal routine design: {exc}") from exc
    inputs = DesignInputs(cfg.gimbal, cfg.noise, site, product, len(cfg.slots), servo_timing(cfg))
    design = design_routine(inputs, options)
    flags = {"--product": args.product, "--site": args.site, "--margin": args.margin, "--name": args.name,
             "--min-dwell-s": args.min_dwell_s, "--min-still-s": args.min_still_s, "--min-dof": args.min_dof,
             "--verify-poses": args.verify_poses, "--out": args.out}
    command = " ".join(["linecal routine design", f"--config {args.config}",
                        *(f"{k} {v}" for k, v in flags.items() if v is not None)])
    header = "\n".join(part for part in (args.note, design_header(design, command)) if part)
    text = routine_toml(design.routine, header, step_notes(design))
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    elif not args.json:
        sys.stdout.write(text)
    p = design.prediction
    if args.json:
        print(json.dumps({"routine": design.routine.name, "out": str(args.out) if args.out else None,
                          "cycle_s": p["cycle_s"], "margin": options.margin, "target_ratio": design.target_ratio,
                          "worst": p["worst"], "breakdown": design.breakdown, "bounds": design.bounds,
                          "structures": design.structures, "check": p}))
        return 0
    say = sys.stderr if args.out is None else sys.stdout  # the routine itself may be on stdout
    parts = ", ".join(f"{k.removesuffix('_s').replace('_', ' ')} {v:.1f} s" for k, v in design.breakdown.items())
    print(f"{design.routine.name}: predicted cycle {p['cycle_s']:.1f} s ({parts}), "
          f"{p['units_per_hour']:.0f} units per hour per gimbal of {p['slots']} slot(s)", file=say)
    for line in design.bounds:
        print(f"  {line}", file=say)
    if args.out is not None:
        print(f"written to {args.out}; `linecal routine check {args.out} --config {args.config}` checks it", file=say)
    return 0
