"""Station commands: ``linecal station``, ``linecal gimbal ...``, ``linecal routine check``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    st = sub.add_parser("station", help="run the station agent of one gimbal (headless)")
    st.add_argument("--config", type=Path, required=True, help="station file (TOML)")
    st.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="router endpoint, e.g. tcp/10.0.0.1:7447 (overrides the file)")
    st.add_argument("--runs", type=int, default=1, help="batches of units to run (0: until stopped)")
    st.add_argument("--serial", action="append", default=[], metavar="SLOT=SERIAL",
                    help="unit serial in a slot (simulated stations make their own)")
    st.add_argument("--serials-file", type=Path, metavar="FILE",
                    help="before each run, wait for FILE (lines SLOT=SERIAL, e.g. written by a barcode scanner), "
                         "read it and remove it")
    st.set_defaults(handler=_run_station)

    gim = sub.add_parser("gimbal", help="manual control of a gimbal (move, home, status)")
    acts = gim.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name, text in (("move", "move to angles"), ("home", "Go Home"), ("status", "positions and errors")):
        p = acts.add_parser(name, help=text)
        p.add_argument("--port", help="Maestro command port (device path or URL)")
        p.add_argument("--config", type=Path, help="station file for the gimbal mapping and port")
        p.add_argument("--device", type=int, help="Pololu protocol device number (compact protocol if unset)")
        if name == "move":
            for ax in ("pan", "roll", "tilt"):
                p.add_argument(f"--{ax}", type=float, default=0.0, help=f"{ax} angle in degrees (default 0)")
            p.add_argument("--no-wait", action="store_true", help="send the targets and return")
        p.set_defaults(handler=_run_gimbal)

    sim = sub.add_parser("sim", help="simulated hardware for a station, served on pseudo-terminals")
    sacts = sim.add_subparsers(dest="action", required=True, metavar="ACTION")
    serve = sacts.add_parser("serve", help="serve a station file's fake Maestro and IMUs on ptys (real time)")
    serve.add_argument("--config", type=Path, required=True, help="station file with a [simulator] section")
    serve.add_argument("--ports-out", type=Path, help="write the pty paths here (JSON) once they are up")
    serve.set_defaults(handler=_run_sim_serve)

    rt = sub.add_parser("routine", help="calibration routine files")
    racts = rt.add_subparsers(dest="action", required=True, metavar="ACTION")
    ck = racts.add_parser("check", help="validate a routine against the gimbal limits")
    ck.add_argument("file", type=Path, nargs="?", help="routine TOML (default: the report's routine)")
    ck.add_argument("--config", type=Path, help="station file whose gimbal limits apply")
    ck.add_argument("--json", action="store_true")
    ck.set_defaults(handler=_run_routine_check)


def _parse_serials(items: list[str]) -> dict[int, str] | None:
    from shared.errors import ConfigError

    if not items:
        return None
    out = {}
    for item in items:
        slot, sep, serial = item.partition("=")
        if not sep or not slot.isdigit() or not serial:
            raise ConfigError(f"--serial {item!r}: expected SLOT=SERIAL, e.g. 0=IMU-00042")
        out[int(slot)] = serial
    return out


def _next_batch(path: Path, log: Any) -> dict[int, str] | None:
    """Wait for the operator's batch file, read it, remove it (so each batch runs once)."""
    import time

    log.info("waiting for the next batch of units in %s (lines SLOT=SERIAL)", path)
    while not path.exists():
        time.sleep(0.5)  # a file appears: polling is the portable way to notice it
    items = [ln.strip() for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    path.unlink()
    return _parse_serials(items)


def _run_station(args: argparse.Namespace) -> int:
    import logging

    from stations.config import load_station
    from stations.runner import build_station

    config = load_station(args.config)
    if args.connect:
        config = config.model_copy(update={"bus": config.bus.model_copy(update={"connect": args.connect})})
    station = build_station(config)
    log = logging.getLogger("linecal.station")
    failures = 0
    stopping = False

    def on_term(*_: object) -> None:  # systemd stop: end the run cleanly, with its reason on the bus
        nonlocal stopping
        stopping = True
        station.agent.abort("the station was stopped (SIGTERM) during the run")

    signal.signal(signal.SIGTERM, on_term)
    try:
        i = 0
        while (args.runs == 0 or i < args.runs) and not stopping:
            serials = _next_batch(args.serials_file, log) if args.serials_file else _parse_serials(args.serial)
            outcome = station.run(i, serials)
            failures += not outcome.completed
            i += 1
    except KeyboardInterrupt:
        station.agent.abort("stopped by the operator")
        log.info("stopping")
    finally:
        station.close()
    return 1 if failures else 0


def _gimbal(args: argparse.Namespace) -> Any:
    from shared.errors import ConfigError
    from stations.clock import ScaledClock
    from stations.config import load_station
    from stations.gimbal import Gimbal, GimbalConfig
    from stations.maestro.driver import MaestroDriver

    gimbal_cfg = GimbalConfig()
    port, device = args.port, args.device
    if args.config is not None:
        cfg = load_station(args.config)
        gimbal_cfg = cfg.gimbal
        port = port or cfg.maestro.port
        device = device if device is not None else cfg.maestro.device
    if port is None:
        raise ConfigError("no Maestro port: pass --port (e.g. /dev/ttyACM0) or --config STATION.toml")
    driver = MaestroDriver(port, device=device)
    try:
        driver.probe()  # before anything moves: is this a Maestro at all?
    except BaseException:
        driver.close()
        raise
    return Gimbal(gimbal_cfg, driver, ScaledClock(1.0))


def _run_gimbal(args: argparse.Namespace) -> int:
    from shared.wire.messages import Pose

    gimbal = _gimbal(args)
    try:
        if args.action == "move":
            pose = Pose(pan_deg=args.pan, roll_deg=args.roll, tilt_deg=args.tilt)
            targets = gimbal.command(pose) if args.no_wait else gimbal.config.targets(pose)
            if not args.no_wait:
                gimbal.configure()
                gimbal.move(pose)
            print("targets (quarter-us): " + ", ".join(f"{k} {v}" for k, v in targets.items()))
        elif args.action == "home":
            gimbal.home()
            print("Go Home sent")
        pose, errors = gimbal.status()
        print(f"position: pan {pose.pan_deg:.2f} deg, roll {pose.roll_deg:.2f} deg, tilt {pose.tilt_deg:.2f} deg")
        print("errors: " + (", ".join(errors) if errors else "none"))
    finally:
        gimbal.servos.close()
    return 0


def _run_routine_check(args: argparse.Namespace) -> int:
    from stations.config import load_station
    from stations.gimbal import GimbalConfig
    from stations.routine import check_routine, default_routine, load_routine

    routine = load_routine(args.file) if args.file else default_routine()
    gimbal = load_station(args.config).gimbal if args.config else GimbalConfig()
    report = check_routine(routine, gimbal)
    if args.json:
        print(json.dumps(report.model_dump()))
    else:
        print(f"routine {routine.name}: {report.poses} static poses, {report.rotations} gyro rotations, "
              f"{report.segments} segments, estimated cycle time {report.cycle_time_s:.0f} s")
        for problem in report.problems:
            print(f"  problem: {problem}", file=sys.stderr)
    return 1 if report.problems else 0


def _run_sim_serve(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from shared.atomic import write_text_atomic
    from shared.errors import ConfigError
    from stations.config import load_station
    from stations.sim.pty_server import PtyServer
    from stations.sim.world import SimWorld

    cfg = load_station(args.config)
    if cfg.simulator is None:
        raise ConfigError(f"{args.config} has no [simulator] section: nothing to simulate")
    world = SimWorld(cfg.station, cfg.simulator, cfg.gimbal, {s.slot: s.adapter for s in cfg.slots})
    servers = {"maestro": PtyServer(world.maestro)}
    for s in cfg.slots:
        servers[f"imu{s.slot}"] = PtyServer(world.device(f"imu{s.slot}"))
    ports = {name: srv.path for name, srv in servers.items()}
    if args.ports_out:
        write_text_atomic(args.ports_out, json.dumps(ports))
    logging.getLogger("linecal.sim").info("simulated %s ready on %s", cfg.station, ports)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    for srv in servers.values():
        srv.close()
    return 0
