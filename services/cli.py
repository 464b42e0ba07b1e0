"""Line-server commands: ``linecal router``, ``linecal solver``, ``linecal results``."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger("linecal")


def register(sub: Any) -> None:
    r = sub.add_parser("router", help="the line's Zenoh router (zenohd can take its place)")
    r.add_argument("--listen", action="append", metavar="ENDPOINT", help="default tcp/0.0.0.0:7447")
    r.add_argument("--config", type=Path, help="Zenoh configuration file (json5), as zenohd takes it")
    r.set_defaults(handler=_run_router)

    s = sub.add_parser("solver", help="the solver service: assembles datasets and fits every unit")
    s.add_argument("--config", type=Path, help="solver configuration (TOML)")
    s.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint")
    s.add_argument("--line", help="line name")
    s.add_argument("--status", action="store_true",
                   help="print the counters of the running solver (runs, fits, batch sizes, rejects, latency)")
    s.set_defaults(handler=_run_solver)

    res = sub.add_parser("results", help="the results service, and look-ups of stored calibrations")
    acts = res.add_subparsers(dest="action", metavar="ACTION")
    res.add_argument("--config", type=Path, help="results configuration (TOML)")
    res.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint")
    res.add_argument("--line", help="line name")
    res.add_argument("--out", type=Path, help="results directory")
    res.set_defaults(handler=_run_results, action=None)
    ls = acts.add_parser("list", help="stored calibrations (from the results directory)")
    ls.add_argument("--out", type=Path, required=True)
    ls.add_argument("--serial")
    ls.set_defaults(handler=_results_list)
    sh = acts.add_parser("show", help="the latest calibration of a unit")
    sh.add_argument("serial")
    sh.add_argument("--out", type=Path, help="read the results directory")
    sh.add_argument("--connect", action="append", metavar="ENDPOINT", help="ask the results service over the bus")
    sh.add_argument("--line", default="line")
    sh.add_argument("--json", action="store_true")
    sh.set_defaults(handler=_results_show)


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()


def _run_router(args: argparse.Namespace) -> int:
    import zenoh

    from shared.bus import BusConfig, open_session
    from shared.errors import BusError, ConfigError

    if args.config is not None:
        try:
            conf = zenoh.Config.from_file(str(args.config))
            if args.listen:
                conf.insert_json5("listen/endpoints", json.dumps(args.listen))
            session = zenoh.open(conf)
        except (zenoh.ZError, OSError) as exc:
            raise (ConfigError if isinstance(exc, OSError) else BusError)(
                f"cannot start the router from {args.config}: {exc}") from exc
    else:
        session = open_session(BusConfig(mode="router", listen=args.listen or ["tcp/0.0.0.0:7447"]))
    log.info("router ready (zid %s), listening on %s", session.zid(), ", ".join(args.listen or ["config"]))
    try:
        _wait_for_signal()
    finally:
        session.close()
    return 0


def _bus_override(cfg: Any, args: argparse.Namespace) -> Any:
    update: dict[str, Any] = {}
    if getattr(args, "connect", None):
        update["bus"] = cfg.bus.model_copy(update={"connect": args.connect})
    if getattr(args, "line", None):
        update["line"] = args.line
    if getattr(args, "out", None):
        update["out"] = args.out
    return cfg.model_copy(update=update) if update else cfg


def _serve(cfg: Any, make: Any, who: str) -> int:
    """Run a service on its own session until SIGINT or SIGTERM."""
    from shared.bus import open_session, watch_bus

    session = open_session(cfg.bus)
    watch = watch_bus(session, who)
    service = make(session, cfg)
    try:
        _wait_for_signal()
    finally:
        service.close()
        del watch
        session.close()
    return 0


def _run_solver(args: argparse.Namespace) -> int:
    from services.solver.service import SolverConfig, SolverService
    from shared.fileconfig import load_toml

    cfg = SolverConfig() if args.config is None else load_toml(args.config, SolverConfig, ("spool", "product_file"))
    cfg = _bus_override(cfg, args)
    if args.status:
        return _solver_status(cfg)
    return _serve(cfg, SolverService, "solver")


def _solver_status(cfg: Any) -> int:
    from shared.bus import open_session
    from shared.errors import BusError
    from shared.wire.keys import LineKeys

    session = open_session(cfg.bus.model_copy(update={"connect_retry": False}))
    try:
        answers = [r.ok.payload.to_bytes() for r in session.get(LineKeys(cfg.line).solver_status, timeout=5.0)
                   if r.ok is not None]
    finally:
        session.close()
    if not answers:
        raise BusError(f"no solver of line {cfg.line!r} answered on {cfg.bus.connect}; is it running?")
    for answer in answers:
        print(json.dumps(json.loads(answer), indent=2))
    return 0


def _run_results(args: argparse.Namespace) -> int:
    from services.results.service import ResultsConfig, ResultsService
    from shared.fileconfig import load_toml

    cfg = load_toml(args.config, ResultsConfig, ("out",)) if args.config else ResultsConfig()
    return _serve(_bus_override(cfg, args), ResultsService, "results service")


def _results_list(args: argparse.Namespace) -> int:
    from services.results.store import ResultStore

    store = ResultStore(args.out)
    rows = store.list(args.serial)
    print(f"{'unit':<24}{'verdict':<9}{'station':<14}{'ended':<26}run")
    for r in rows:
        print(f"{r.unit_serial:<24}{r.verdict:<9}{r.station:<14}{r.ended_at:<26}{r.run_id}")
    print(f"{len(rows)} calibration(s) in {store.out}")
    store.close()
    return 0


def _results_show(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError, DataError
    from shared.records import CalibrationRecord, SensorCalibration, load_record

    record: CalibrationRecord | None
    if args.connect:
        from shared.bus import BusConfig, open_session
        from shared.wire.keys import LineKeys

        session = open_session(BusConfig(connect=args.connect))
        try:
            record = None
            for reply in session.get(LineKeys(args.line).results_latest(args.serial), timeout=5.0):
                if reply.ok is not None:
                    record = load_record(reply.ok.payload.to_bytes())
                elif reply.err is not None:
                    raise DataError(reply.err.payload.to_string())
        finally:
            session.close()
    elif args.out:
        from services.results.store import ResultStore

        store = ResultStore(args.out)
        record = store.latest(args.serial)
        store.close()
    else:
        raise ConfigError("say where to look: --out DIR (the results directory) or --connect ENDPOINT")
    if record is None:
        raise DataError(f"no calibration of unit {args.serial!r} is stored")
    if args.json:
        print(record.model_dump_json(indent=2))
        return 0
    print(f"unit {record.unit_serial}: {record.verdict.value}  (station {record.station}, run {record.run_id}, "
          f"ended {record.ended_at})")
    for cal in (record.accel, record.mag, record.gyro):
        if isinstance(cal, SensorCalibration):
            print(f"  {cal.sensor.value:<6}{cal.verdict.value:<6} gain {cal.gain}  bias {cal.bias}  "
                  f"rms {cal.quality.rms:.3g} {cal.quality.residual_unit}")
        else:
            print(f"  {cal.sensor.value:<6}ERROR  {cal.reason}")
    return 0
