"""Station commands: ``linecal station``, ``linecal command ...`` (commands to a station over the bus),
``linecal gimbal ...``, ``linecal routine check``, ``linecal sim serve``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.errors import ConfigError, DataError, LinecalError
from shared.serials import check_serial, shown

log = logging.getLogger("linecal.station")

#: Exit codes of ``linecal command``: the station refused the command (the reason on stderr; bad options
#: exit 2 as well, as everywhere in linecal), and no station answered.
EXIT_REFUSED = 2
EXIT_NO_ANSWER = 3
#: Exit code of ``linecal station`` when the agent gave up reopening a device ([supervision]
#: reopen_attempts): EX_TEMPFAIL of sysexits, so a service manager's restart-on-failure starts it afresh.
EXIT_DEVICES_LOST = 75

_STATION_EPILOG = (
    "exit codes: 0 done (every unit of every run filed by the results service, or stopped by SIGTERM), 1 a batch "
    "failed or some of its units were not filed (the log says per unit: filed, failed, rejected or lost), 2 bad "
    "options or configuration, "
    "130 stopped by SIGINT, "
    f"{EXIT_DEVICES_LOST} a device (IMU or Maestro port) stayed down after reopen_attempts attempts in a row "
    "([supervision] of the station file); a service manager should restart the station then.")


def register(sub: Any) -> None:
    st = sub.add_parser("station", help="run the station agent of one gimbal (headless)", epilog=_STATION_EPILOG)
    st.add_argument("--config", type=Path, required=True, help="station file (TOML)")
    st.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="router endpoint, e.g. tcp/10.0.0.1:7447 (overrides the file)")
    st.add_argument("--runs", type=int, default=1, help="batches of units to run (0: until stopped)")
    st.add_argument("--report-timeout-s", type=float, default=120.0,
                    help="how long to wait for the solver's final report on each completed run (every unit "
                         "filed, or failed; default 120); a run without one counts as failed (its units lost); 0: "
                         "do not wait")
    st.add_argument("--serial", action="append", default=[], metavar="SLOT=SERIAL",
                    help="unit serial in a slot, at least one; a slot not given is left empty (simulated stations "
                         "make their own)")
    st.add_argument("--serials-file", type=Path, metavar="FILE",
                    help="before each run, wait for FILE (lines SLOT=SERIAL, e.g. written by a barcode scanner), "
                         "read it and remove it; a bad file is kept as FILE.rejected")
    st.add_argument("--commands", action="store_true",
                    help="take batches from start commands on the bus (linecal command, the console) as well as "
                         "from --serials-file, whichever comes first; without it a start command is refused "
                         "(abort, home and jog are always answered)")
    st.add_argument("--state-dir", type=Path, metavar="DIR",
                    help="write the station's files (the simulator's truth file) under DIR")
    st.set_defaults(handler=_run_station)

    cm = sub.add_parser("command", help="send a command to a station over the bus: start, abort, home, jog",
                        epilog=f"exit codes: 0 accepted, {EXIT_REFUSED} refused by the station (the reason on "
                               f"stderr) or bad options, {EXIT_NO_ANSWER} no station answered")
    cm.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/10.0.0.1:7447")
    cm.add_argument("--zenoh-config", type=Path, metavar="FILE",
                    help="Zenoh client configuration (json5), e.g. a secure line's console file")
    cm.add_argument("--line", required=True, help="line name")
    cm.add_argument("--station", required=True, help="station id")
    cm.add_argument("--timeout-s", type=float, default=5.0, help="how long to wait for the answer (default 5)")
    cacts = cm.add_subparsers(dest="action", required=True, metavar="ACTION")
    c_start = cacts.add_parser("start", help="start a batch: the unit serial of each slot (SLOT= for an empty slot)")
    c_start.add_argument("serials", nargs="+", metavar="SLOT=SERIAL")
    c_abort = cacts.add_parser("abort", help="abort the running batch")
    c_abort.add_argument("--reason", default="operator", help="why (it becomes the run's abort reason)")
    cacts.add_parser("home", help="Go Home (only when idle)")
    c_jog = cacts.add_parser("jog", help="move the idle gimbal to absolute angles (an axis not given: 0 deg)")
    for ax in ("pan", "roll", "tilt"):
        c_jog.add_argument(f"--{ax}", type=float, default=0.0, help=f"{ax} angle in degrees (default 0)")
    cm.set_defaults(handler=_run_command)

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
    serve.add_argument("--state-dir", type=Path, metavar="DIR",
                       help="write the simulator's truth file (the file's truth_out name) under DIR; default: "
                            "in the current directory, never beside the station file")
    serve.set_defaults(handler=_run_sim_serve)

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


@dataclass(frozen=True)
class Batch:
    """The units of one run: serial per slot, and the slots the file leaves empty (no unit there)."""

    serials: dict[int, str]
    empty: list[int]


def _slot_number(slot_text: str, where: str, slots: list[int], taken: set[int]) -> int:
    if not (slot_text.isascii() and slot_text.isdigit()):
        raise DataError(f"{where}: expected SLOT=SERIAL with a slot number, e.g. 0=IMU-00042")
    slot = int(slot_text)
    if slot not in slots:
        raise DataError(f"{where}: slot {slot} is not a slot of this station (its slots: "
                        f"{', '.join(map(str, slots))})")
    if slot in taken:
        raise DataError(f"{where}: slot {slot} twice; give each slot once")
    return slot


def _slot_serial(slot_text: str, serial: str, where: str, slots: list[int], out: dict[int, str],
                 empty: tuple[int, ...] = ()) -> None:
    slot = _slot_number(slot_text, where, slots, {*out, *empty})
    check_serial(serial, f"{where}: serial")
    for other, known in out.items():
        if known == serial:
            raise DataError(f"{where}: unit serial {serial!r} is given for slots {other} and {slot}; a unit can be "
                            "in one slot only")
    out[slot] = serial


def parse_serial_args(items: list[str], slots: list[int]) -> dict[int, str]:
    """``--serial SLOT=SERIAL`` items: serials by the rule of ``shared.serials``, slots of this station, each
    slot and each serial once."""
    out: dict[int, str] = {}
    for item in items:
        slot_text, sep, serial = item.partition("=")
        if not sep or not serial:
            raise DataError(f"--serial {shown(item)}: expected SLOT=SERIAL, e.g. 0=IMU-00042")
        _slot_serial(slot_text.strip(), serial, f"--serial {shown(item)}", slots, out)
    return out


def parse_batch(text: str, slots: list[int], name: str) -> Batch:
    """A batch file: one ``SLOT=SERIAL`` line per slot; ``SLOT=`` (nothing after ``=``) means no unit in
    that slot; blank lines and ``#`` comments are ignored."""
    serials: dict[int, str] = {}
    empty: list[int] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{name} line {n}"
        slot_text, sep, serial = line.partition("=")
        if not sep:
            raise DataError(f"{where}: {shown(line)} is not SLOT=SERIAL (e.g. 0=IMU-00042; 1= for an empty slot)")
        slot_text, serial = slot_text.strip(), serial.strip()
        if serial:
            _slot_serial(slot_text, serial, where, slots, serials, tuple(empty))
        else:
            empty.append(_slot_number(slot_text, where, slots, {*serials, *empty}))
    if not serials:
        raise DataError(f"{name} names no unit (no SLOT=SERIAL line with a serial)")
    return Batch(serials, sorted(empty))


def _reject(path: Path, reason: str) -> None:
    kept = path.with_name(path.name + ".rejected")
    try:
        os.replace(path, kept)
    except OSError as exc:
        log.error("%s rejected, and it could not be kept as %s (%s): %s", path, kept.name, exc.strerror, reason)
        path.unlink(missing_ok=True)  # never run the same bad file again
        return
    log.error("%s rejected (kept as %s): %s", path, kept.name, reason)


class BatchFile:
    """The operator's batch file, looked at by ``poll``: a file unchanged since the look before is read
    and removed (so each batch runs once); a bad file is renamed ``<name>.rejected`` with the reason
    logged."""

    def __init__(self, path: Path, slots: list[int]) -> None:
        self.path = path
        self.slots = slots
        self._seen: tuple[int, int] | None = None

    def poll(self) -> dict[int, str] | None:
        """The batch in the file if it is there and complete, else None (look again later)."""
        path = self.path
        try:
            st = path.stat()
        except FileNotFoundError:
            self._seen = None
            return None
        now = (st.st_size, st.st_mtime_ns)
        if now != self._seen:  # new or still being written: read it once it holds still
            self._seen = now
            return None
        self._seen = None
        try:
            batch = parse_batch(path.read_text(encoding="utf-8"), self.slots, path.name)
        except (DataError, UnicodeDecodeError) as exc:
            _reject(path, str(exc))
            log.info("waiting for the next batch of units in %s (lines SLOT=SERIAL)", path)
            return None
        except OSError as exc:
            _reject(path, f"cannot be read: {exc.strerror}")
            return None
        path.unlink(missing_ok=True)
        return batch.serials


def _with_state_dir(config: Any, state_dir: Path) -> Any:
    """The files a station writes (the simulator's truth file) go under ``state_dir``."""
    sim = config.simulator
    if sim is None or sim.truth_out is None:
        return config
    return config.model_copy(update={"simulator": sim.model_copy(update={"truth_out": state_dir / sim.truth_out.name})})


def _filed(station: Any, run_id: str, timeout_s: float) -> bool:
    """Wait for the solver's final report on a completed run (every unit filed by the results service, or
    the run failed) and log per unit what became of it: filed, failed (or rejected), or lost (no final word
    in time). False unless every unit was filed. The session stays open meanwhile, so nothing unsent is
    dropped, and the run stays retained for a solver that takes it over."""
    if timeout_s <= 0:
        return True
    report = station.agent.publisher.wait_report(run_id, timeout_s)
    serials = [station.serials[s] for s in sorted(station.serials)] if getattr(station, "serials", None) else []
    if report is None or not report.final:
        got = f"only a {report.status!r} report" if report is not None else "no report"
        log.error("run %s: %s from the solver within %g s; units lost (not known to be filed): %s. Look at the "
                  "solver's log and `linecal solver --status`; the station keeps the run for a solver to fetch "
                  "while it runs", run_id, got, timeout_s, ", ".join(serials) or "?")
        return False
    units = {u.unit_serial: u for u in report.units}
    for serial in serials or list(units):
        u = units.get(serial)
        if u is None:
            log.error("run %s unit %s failed: %s", run_id, serial, report.reason or "the solver reported no record")
        elif u.status == "filed":
            log.info("run %s unit %s filed: %s (%s)", run_id, serial, u.verdict.value, u.ack)
        else:
            log.error("run %s unit %s %s: %s", run_id, serial, u.status, "; ".join(u.reasons) or report.reason)
    if report.status != "filed":
        what = "fitted" if not report.units else "filed"  # no units: the run never reached the fits
        log.error("run %s was not %s: %s; run the failed units again", run_id, what, report.reason)
        return False
    log.info("run %s fitted: %s; every unit filed (solver %s)", run_id,
             ", ".join(f"{u.unit_serial} {u.verdict.value}" for u in report.units), report.worker or "?")
    return True


def _run_station(args: argparse.Namespace) -> int:
    from stations.agent import new_run_id
    from stations.commands import QueuedBatch, StationCommands
    from stations.config import load_station
    from stations.runner import build_station

    config = load_station(args.config)
    slots = [s.slot for s in config.slots]
    # every serial is checked before anything connects or moves
    serials = parse_serial_args(args.serial, slots) if args.serial else None
    if serials is not None and args.serials_file:
        raise ConfigError("give the units either with --serial or with --serials-file, not both")
    if serials is not None and args.commands:
        raise ConfigError("--commands takes the batches from start commands on the bus (and --serials-file): give "
                          "no --serial with it")
    if serials is None and args.serials_file is None and config.simulator is None and not args.commands:
        raise ConfigError(f"no unit serials: pass --serial SLOT=SERIAL for each slot with a unit (slots "
                          f"{', '.join(map(str, slots))}), --serials-file FILE or --commands")
    if args.serials_file is not None and not args.serials_file.parent.is_dir():
        raise ConfigError(f"--serials-file {args.serials_file}: the folder {args.serials_file.parent} does not exist; "
                          "create it (the systemd unit's RuntimeDirectory does) or give another path")
    if args.runs < 0:
        raise ConfigError(f"--runs {args.runs}: give 0 (until stopped) or a number of batches")
    if args.state_dir is not None:
        config = _with_state_dir(config, args.state_dir)
    if args.connect:
        config = config.model_copy(update={"bus": config.bus.model_copy(update={"connect": args.connect})})
    station = build_station(config)
    try:
        # always declared: abort, home and jog work on every station; start only with --commands
        commands = StationCommands(station, accept_start=args.commands, not_started=(
            f"station {config.station} does not take start commands: it was started without --commands (its "
            f"batches come from {'--serials-file' if args.serials_file else '--serial or the simulator'})"))
    except BaseException:
        station.close()
        raise
    failures = 0
    stop = threading.Event()
    stopped_by: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:  # systemd stop or Ctrl-C: end cleanly, reason on the bus
        name = signal.Signals(signum).name
        stopped_by.append(name)
        stop.set()
        commands.interrupt()
        station.agent.shutdown(f"the station was stopped ({name})")

    def on_lost() -> None:  # a device stayed down: end the batch wait too
        stop.set()
        commands.interrupt()

    station.agent.on_lost = on_lost
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    watch = BatchFile(args.serials_file, slots) if args.serials_file else None
    waits = " or ".join(([f"{args.serials_file} (lines SLOT=SERIAL)"] if watch else [])
                        + ([f"a start command on {commands.key}"] if args.commands else []))
    try:
        i = 0
        while (args.runs == 0 or i < args.runs) and not stop.is_set():
            if waits:
                log.info("waiting for the next batch of units: %s", waits)
                batch = commands.next_batch(stop, watch)
                if batch is None:
                    break
            else:
                batch = QueuedBatch(serials, new_run_id(config.station), "command line")
                commands.claim(batch)  # start commands are refused here: nothing else can hold the station
            if stop.is_set():
                break
            outcome = commands.run(i, batch)
            if stop.is_set():
                break  # aborted on request or the agent gave up: not a failed batch
            failures += not (outcome.completed and _filed(station, outcome.run_id, args.report_timeout_s))
            i += 1
    finally:
        commands.close()
        station.close()
    if station.agent.lost.is_set() and not stopped_by:
        log.error("exiting with code %d so that the station is started afresh: %s", EXIT_DEVICES_LOST,
                  station.agent.lost_reason)
        return EXIT_DEVICES_LOST
    if stopped_by:
        log.info("stopping (%s)", stopped_by[0])
        return 130 if stopped_by[0] == "SIGINT" else 0
    return 1 if failures else 0


def parse_start_items(items: list[str]) -> dict[str, str]:
    """``linecal command start`` items: ``SLOT=SERIAL`` (``SLOT=`` an empty slot), each slot once; the serials
    themselves are judged by the station (its slots, the serial rule)."""
    out: dict[str, str] = {}
    for item in items:
        slot, sep, serial = item.partition("=")
        slot = slot.strip()
        if not sep or not slot:
            raise DataError(f"start {shown(item)}: expected SLOT=SERIAL, e.g. 0=IMU-00042 (0= for an empty slot)")
        if slot in out:
            raise DataError(f"start {shown(item)}: slot {slot} twice; give each slot once")
        out[slot] = serial
    return out


def _run_command(args: argparse.Namespace) -> int:
    from shared.bus import BusConfig
    from shared.wire.commands import (
        AbortCommand,
        HomeCommand,
        JogCommand,
        NoAnswerError,
        StartCommand,
        send_command,
    )

    command: StartCommand | AbortCommand | HomeCommand | JogCommand
    if args.action == "start":
        command = StartCommand(serials=parse_start_items(args.serials))
    elif args.action == "abort":
        command = AbortCommand(reason=args.reason)
    elif args.action == "home":
        command = HomeCommand()
    else:
        command = JogCommand(pan_deg=args.pan, roll_deg=args.roll, tilt_deg=args.tilt)
    if not args.connect and args.zenoh_config is None:
        raise ConfigError("say where the bus is: --connect ENDPOINT (e.g. tcp/10.0.0.1:7447) or --zenoh-config FILE")
    if args.timeout_s <= 0:
        raise ConfigError(f"--timeout-s {args.timeout_s:g}: give a positive number of seconds")
    try:
        session = open_client(BusConfig(connect=args.connect or [], connect_retry=False,
                                        config_file=args.zenoh_config))
    except NoAnswerError as exc:
        print(f"linecal command: {exc}", file=sys.stderr)
        return EXIT_NO_ANSWER
    try:
        reply = send_command(session, args.line, args.station, command, args.timeout_s)
    except NoAnswerError as exc:
        print(f"linecal command: {exc}", file=sys.stderr)
        return EXIT_NO_ANSWER
    finally:
        session.close()
    if not reply.accepted:
        print(f"linecal command: station {args.station} refused {command.command}: {reply.reason}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"{command.command} accepted by station {args.station}" + (f": run {reply.run_id}" if reply.run_id else ""))
    return 0


def open_client(config: Any) -> Any:
    """A client session on the router(s) of ``config`` (a ``BusConfig``), tried once: a router that cannot
    be reached is ``NoAnswerError`` (exit 3, no answer), said in our words rather than Zenoh's."""
    from shared.bus import open_session
    from shared.errors import BusError
    from shared.wire.commands import NoAnswerError

    config = config.model_copy(update={"connect_retry": False})
    config.zenoh_config()  # a bad configuration file is bad input (exit 2), not a router that is away
    try:
        return open_session(config)
    except BusError as exc:
        where = ", ".join(config.connect) if config.connect else (
            f"the endpoints of {config.config_file}" if getattr(config, "config_file", None) else "?")
        raise NoAnswerError(f"cannot reach the router at {where}: is it running?") from exc


def _sim_world(cfg: Any, keep_truth: bool = True) -> Any:
    from stations.sim.world import SimWorld

    sim = cfg.simulator if keep_truth else cfg.simulator.model_copy(update={"truth_out": None})
    return SimWorld(cfg.station, sim, cfg.gimbal, {s.slot: s.adapter for s in cfg.slots})


def _gimbal(args: argparse.Namespace) -> tuple[Any, Any]:
    """The gimbal to command, and the simulated world behind it (or None)."""
    from stations.clock import ScaledClock
    from stations.config import load_station
    from stations.gimbal import Gimbal, GimbalConfig
    from stations.maestro.driver import MaestroDriver

    gimbal_cfg = GimbalConfig()
    port, device, timeout_s, baudrate = args.port, args.device, 0.2, 115200
    clock: Any = ScaledClock(1.0)
    world = None
    if args.config is not None:
        cfg = load_station(args.config)
        gimbal_cfg = cfg.gimbal
        port = port or cfg.maestro.port
        device = device if device is not None else cfg.maestro.device
        timeout_s, baudrate = cfg.maestro.timeout_s, cfg.maestro.baudrate
        if args.port is None and cfg.simulator is not None and port.startswith("linecalsim://"):
            # the simulated gimbal lives in this process: it starts at home each time. For one that keeps
            # its place between commands: `linecal sim serve --config ...` and --port its Maestro pty.
            world = _sim_world(cfg, keep_truth=False).register()
            clock = world.clock
            log.info("simulated gimbal of %s in this process (it starts at home; `linecal sim serve` keeps one "
                     "running)", cfg.station)
    if port is None:
        raise ConfigError("no Maestro port: pass --port (e.g. /dev/ttyACM0) or --config STATION.toml")
    try:
        driver = MaestroDriver(port, device=device, timeout_s=timeout_s, baudrate=baudrate)
        try:
            driver.probe()  # before anything moves: is this a Maestro at all?
        except BaseException:
            driver.close()
            raise
    except BaseException:
        if world is not None:
            world.unregister()
        raise
    return Gimbal(gimbal_cfg, driver, clock), world


def _run_gimbal(args: argparse.Namespace) -> int:
    from shared.wire.messages import Pose

    gimbal, world = _gimbal(args)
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
        if world is not None:
            world.unregister()
    return 0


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


def _servo_timing(cfg: Any) -> Any:
    """The simulated servos' slew rates and ring-down when the station file has a [simulator]."""
    if cfg is None or cfg.simulator is None:
        return None
    import math

    from stations.routine import ServoTiming
    from stations.sim.physics import HS645MG, HS785_2TO1

    servos = {"pan": HS785_2TO1, "roll": HS785_2TO1, "tilt": HS645MG} | {str(k): v for k, v in
                                                                         cfg.simulator.servos.items()}
    # a second-order servo's oscillation decays within 2 % in 4 / (damping * natural angular frequency)
    ring_s = max(4 / (s.damping * 2 * math.pi * s.natural_hz) for s in servos.values())
    return ServoTiming(slew_dps={n: s.slew_dps for n, s in servos.items()}, ring_s=ring_s)


def _finite(x: float) -> float | None:
    import math

    return float(x) if math.isfinite(x) else None


def routine_report(routine: Any, gimbal: Any, noise: Any, site: Any, product: Any, slots: int,
                   servos: Any = None, nominal: Any = None) -> dict[str, Any]:
    """Everything ``linecal routine check`` says about one routine, as a JSON-ready dict: the checks, the
    cycle time and units per hour, every parameter's predicted sd (calibration.json's units), the worst
    parameter against the product's limits and what the site leaves poorly excited. ``nominal`` (a
    ``design.Nominal``) replaces the product's nominal gains (and a zero bias)."""
    from services.calibration.design import Noise, Nominal, Rotation, StaticPose, predict, worst_parameter
    from shared.kinematics import mounting_matrix, sensor_to_world
    from stations.routine import check_routine, plan_routine, rotation_axis_world, rotation_sign

    check = check_routine(routine, gimbal, servos)
    plan = plan_routine(routine, gimbal, servos)
    M = mounting_matrix(*gimbal.mounting_deg)
    poses = [StaticPose(sensor_to_world(p.pose.pan_deg, p.pose.roll_deg, p.pose.tilt_deg, M),
                        max(1, round(p.seconds * noise.rate_hz)), p.label) for p in plan.static]
    rotations = []
    for r in plan.rotations:
        st = r.step
        ax = gimbal.axis(st.gimbal_axis)
        try:
            # the angle the quantised targets really turn, signed as the sensor turns (as the agent states it)
            angle = rotation_sign(st, gimbal.mounting_deg) * (ax.to_deg(ax.to_qus(st.end_deg, st.gimbal_axis))
                                                              - ax.to_deg(ax.to_qus(st.start_deg, st.gimbal_axis)))
        except LinecalError:
            continue  # a problem check_routine reports; the rotation cannot run, so it predicts nothing
        if angle == 0:
            continue
        still = max(1, round(st.still_s * noise.rate_hz))
        rotations.append(Rotation("xyz".index(st.axis), angle, max(1, round(r.move_s * noise.rate_hz)), still, still,
                                  rotation_axis_world(st), r.label))
    gravity = site.gravity_mps2() if site is not None else 9.81
    inclination, azimuth, field_doc = 70.0, 0.0, None
    if site is not None:
        mf = site.magnetic_field()
        inclination = mf.inclination_deg
        # world x is the gimbal's x at pan 0; without its heading it points to magnetic north
        azimuth = 0.0 if site.heading_deg is None else site.heading_deg - mf.declination_deg
        field_doc = mf.model_dump()
    if nominal is None:
        nominal = Nominal.from_limits(product.limits() if product is not None else None, gravity)
    pred = predict(poses, rotations, Noise(noise.accel_mps2, noise.mag, noise.gyro_dps, noise.rate_hz), gravity,
                   inclination, azimuth, nominal=nominal)
    worst = worst_parameter(pred, product.limits()) if product is not None else None
    sd = {k: {part: [_finite(v) for v in vals] for part, vals in d.items()} for k, d in pred.as_json().items()}
    return {
        "routine": routine.name, "routine_hash": routine.digest(), **check.model_dump(),
        "static_poses": len(plan.static), "cycle_s": round(plan.cycle_s, 1), "slots": slots,
        "verify_poses": len(routine.verify.poses_deg) if routine.verify is not None else 0,
        "verify_s": round(plan.verify_s, 1),
        "units_per_hour": round(3600.0 * slots / plan.cycle_s, 1) if plan.cycle_s > 0 else None,
        "predicted_sd": sd,
        "predicted_sd_rel": {k: [_finite(v) for v in p.gain_rel()] for k, p in
                             (("accel", pred.accel), ("mag", pred.mag), ("gyro", pred.gyro))},
        "noise": noise.model_dump(),
        "site": None if site is None else {**site.model_dump(mode="json"), "gravity_mps2": round(gravity, 6),
                                           "magnetic_field": field_doc},
        "gravity_mps2": gravity, "inclination_deg": inclination,
        "product": product.name if product is not None else None, "worst": worst,
        "excitation": pred.excitation,
    }


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def group_problems(problems: list[str]) -> list[str]:
    """``check_routine``'s problems (``WHERE: WHAT``) with the same WHAT said once, with how many poses and
    which steps: a grid outside a range gives one line, not one per pose."""
    groups: dict[str, dict[str, int]] = {}
    for problem in problems:
        where, sep, what = problem.partition(": ")
        if not sep:
            where, what = "", problem
        steps = groups.setdefault(what, {})
        steps[where] = steps.get(where, 0) + 1
    out = []
    for what, steps in groups.items():
        n = sum(steps.values())
        if n == 1:
            where = next(iter(steps))
            out.append(f"{where}: {what}" if where else what)
            continue
        at = ", ".join(w if len(steps) == 1 else f"{w} {k}" for w, k in steps.items())
        out.append(f"{what} (at {n} poses: {at})")
    return out


def _print_reports(reports: list[dict[str, Any]]) -> None:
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
        rows.append((f"{kind} gain sd (relative, x y z)",
                     [" ".join(_fmt(v, 2) for v in r["predicted_sd_rel"][kind]) for r in reports]))
        rows.append((f"{kind} bias sd ({units[kind][0]}, x y z)",
                     [" ".join(_fmt(v, 2) for v in r["predicted_sd"][kind]["bias"]) for r in reports]))
    if any(r["worst"] for r in reports):
        rows.append(("worst against the product", [
            f"{w['parameter']} sd {w['ratio']:.2f}x its limit" if (w := r["worst"]) else "-" for r in reports]))
    width = max(len(n) for n, _ in rows)
    cols = [max(len(r["routine"]), *(len(v[i]) for _, v in rows)) for i, r in enumerate(reports)]
    print(" " * width + "  " + "  ".join(r["routine"].ljust(c) for r, c in zip(reports, cols, strict=True)))
    for name, values in rows:
        print(name.ljust(width) + "  " + "  ".join(v.ljust(c) for v, c in zip(values, cols, strict=True)))
    for r in reports:
        where = (f"site {r['site']['latitude_deg']:g} deg, {r['gravity_mps2']:.4f} m/s^2, inclination "
                 f"{r['inclination_deg']:.1f} deg" if r["site"] else
                 f"no site: {r['gravity_mps2']:g} m/s^2, inclination {r['inclination_deg']:g} deg")
        print(f"{r['routine']}: {where}; diagonal accelerometer and magnetometer model; gyro bias sd is white noise "
              "only (its drift is not predicted)")
        for note in r["excitation"]:
            print(f"  poorly excited: {note}")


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
    servos = _servo_timing(cfg)
    reports = [routine_report(routine, gimbal, noise, site, product, slots, servos)]
    if args.compare:
        reports.append(routine_report(load_routine(args.compare), gimbal, noise, site, product, slots, servos))
    if args.json:
        doc = reports[0] | ({"compare": reports[1]} if len(reports) > 1 else {})
        print(json.dumps(doc))
    else:
        _print_reports(reports)
    bad = [r["routine"] for r in reports if r["problems"]]
    if bad:
        print(f"linecal routine check: routine {' and '.join(bad)} cannot run on this gimbal (problems "
              f"{'in the JSON' if args.json else 'listed first'}); fix them before a station uses it",
              file=sys.stderr)
        return EXIT_REFUSED
    return 0


def _run_sim_serve(args: argparse.Namespace) -> int:
    from shared.atomic import write_text_atomic
    from stations.config import load_station
    from stations.sim.pty_server import PtyServer

    cfg = load_station(args.config)
    if cfg.simulator is None:
        raise ConfigError(f"{args.config} has no [simulator] section: nothing to simulate")
    # the shipped station files sit in a folder that is not ours to write in: the truth goes to the state
    # directory, else the current one
    cfg = _with_state_dir(cfg, args.state_dir if args.state_dir is not None else Path())
    world = _sim_world(cfg)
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
