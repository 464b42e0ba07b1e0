"""Station commands: ``linecal station``, ``linecal command ...`` (commands to a station over the bus),
``linecal gimbal ...``, ``linecal sim serve``."""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Any

from shared.client import CLIENT_FILE_OPTION, add_client_file_option
from shared.errors import ConfigError
from shared.signals import stop_on_signals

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
    add_client_file_option(st, "client-<station>.json5")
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
                    help="write the station's files under DIR: its retained runs (DIR/station-retention, instead "
                         "of the file's [retention] dir) and the simulator's truth file")
    st.set_defaults(handler=_run_station)

    cm = sub.add_parser("command", help="send a command to a station over the bus: start, abort, home, jog",
                        epilog=f"exit codes: 0 accepted, {EXIT_REFUSED} refused by the station (the reason on "
                               f"stderr) or bad options, {EXIT_NO_ANSWER} no station answered")
    cm.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/10.0.0.1:7447")
    add_client_file_option(cm, "client-operator.json5")
    cm.add_argument("--line", required=True, help="line name")
    cm.add_argument("--station", required=True, help="station id")
    cm.add_argument("--timeout-s", type=float, default=5.0, help="how long to wait for the answer (default 5)")
    cm.add_argument("--user", help="your name, sent with the command for the station's log (default: your login "
                                   "name)")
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


def _run_station(args: argparse.Namespace) -> int:
    from shared.batch import parse_serial_args
    from shared.client import with_client_file
    from stations.config import load_station, with_state_dir
    from stations.operation import Batches, operate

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
        config = with_state_dir(config, args.state_dir)
    config = config.model_copy(update={"bus": with_client_file(config.bus, args.connect, args.zenoh_config,
                                                               keeps_connect=True)})
    done = operate(config, Batches(serials, args.serials_file, args.commands), args.runs, args.report_timeout_s)
    if done.lost_reason is not None and done.stopped_by is None:
        log.error("exiting with code %d so that the station is started afresh: %s", EXIT_DEVICES_LOST,
                  done.lost_reason)
        return EXIT_DEVICES_LOST
    if done.stopped_by is not None:
        log.info("stopping (%s)", done.stopped_by)
        return 130 if done.stopped_by == "SIGINT" else 0
    return 1 if done.failures else 0


def _login_name() -> str | None:
    """The login name of whoever runs the command, if it is a user name of the command contract."""
    import getpass

    from shared.wire.commands import USER_NAME_PATTERN

    try:
        name = getpass.getuser()
    except (OSError, KeyError):  # no name for this uid (a container)
        return None
    return name if re.fullmatch(USER_NAME_PATTERN, name) else None


def _run_command(args: argparse.Namespace) -> int:
    from shared.batch import parse_start_items
    from shared.bus import BusConfig
    from shared.client import open_client, with_client_file
    from shared.wire.commands import (
        USER_NAME_PATTERN,
        USER_NAME_RULE,
        AbortCommand,
        HomeCommand,
        JogCommand,
        NoAnswerError,
        StartCommand,
        send_command,
    )

    user = args.user if args.user is not None else _login_name()
    if user is not None and not re.fullmatch(USER_NAME_PATTERN, user):
        raise ConfigError(f"--user {user!r} is not a user name: expected {USER_NAME_RULE}")
    command: StartCommand | AbortCommand | HomeCommand | JogCommand
    if args.action == "start":
        command = StartCommand(serials=parse_start_items(args.serials), user=user)
    elif args.action == "abort":
        command = AbortCommand(reason=args.reason, user=user)
    elif args.action == "home":
        command = HomeCommand(user=user)
    else:
        command = JogCommand(pan_deg=args.pan, roll_deg=args.roll, tilt_deg=args.tilt, user=user)
    if not args.connect and args.zenoh_config is None:
        raise ConfigError("say where the bus is: --connect ENDPOINT (e.g. tcp/10.0.0.1:7447) or "
                          f"{CLIENT_FILE_OPTION} FILE (on a secure line the operator's client-operator.json5)")
    if args.timeout_s <= 0:
        raise ConfigError(f"--timeout-s {args.timeout_s:g}: give a positive number of seconds")
    bus = with_client_file(BusConfig(connect_retry=False), args.connect, args.zenoh_config, keeps_connect=False)
    try:
        session = open_client(bus)
    except NoAnswerError as exc:
        print(f"linecal command: {exc}", file=sys.stderr)
        return EXIT_NO_ANSWER
    try:
        reply = send_command(session, args.line, args.station, command, args.timeout_s)
    except NoAnswerError as exc:
        hint = (f" On a secure line only the operator's identity ({CLIENT_FILE_OPTION} client-operator.json5) and "
                "the console service may command a station." if args.zenoh_config is not None else "")
        print(f"linecal command: {exc}{hint}", file=sys.stderr)
        return EXIT_NO_ANSWER
    finally:
        session.close()
    if not reply.accepted:
        print(f"linecal command: station {args.station} refused {command.command}: {reply.reason}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"{command.command} accepted by station {args.station}" + (f": run {reply.run_id}" if reply.run_id else ""))
    return 0


def _run_gimbal(args: argparse.Namespace) -> int:
    from shared.wire.messages import Pose
    from stations.manual import open_gimbal

    gimbal, world = open_gimbal(args.port, args.config, args.device)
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


def _run_sim_serve(args: argparse.Namespace) -> int:
    from stations.config import load_station
    from stations.simserve import serve_sim

    cfg = load_station(args.config)
    if cfg.simulator is None:
        raise ConfigError(f"{args.config} has no [simulator] section: nothing to simulate")
    # the truth goes to the state directory, else the current one: never beside the station file
    serve_sim(cfg, args.state_dir if args.state_dir is not None else Path(), args.ports_out, stop_on_signals())
    return 0
