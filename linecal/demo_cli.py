"""``linecal demo``: a whole line in one process, with live progress and a summary against the truth.

``--fault NAME`` injects one of the simulator's named faults into gimbal-01 (into its slot 0 for a
fault of one unit); the demo then succeeds when exactly the units the fault affects are not PASS and
every other unit passes. The simulator's truth is written to ``<out>/sim-truth.json``.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

#: The simulator's named faults, as ``stations.sim.faults.FAULT_NAMES`` (a test keeps them equal). Not
#: imported: every ``linecal`` command registers this parser, and the services import little at start.
FAULTS = ("servo-short", "moved-pose", "rate-error", "mounted-rotated", "lag", "cal-write-corrupt")
#: The station the demo's fault goes into, and the slot of a fault of one unit.
FAULTY_STATION = "gimbal-01"
#: The one-time account of ``linecal demo --console`` (its password is new every run).
DEMO_USER = "demo"
FAULTY_SLOT = 0

Unit = tuple[str, int]  # (station, slot)


def register(sub: Any) -> None:
    d = sub.add_parser("demo", help="run a simulated line in-process: router, stations, solver, results")
    d.add_argument("--stations", type=int, default=4, help="simulated gimbals (default 4)")
    d.add_argument("--slots", type=int, default=2, help="IMUs per gimbal (default 2)")
    d.add_argument("--time-scale", type=float, default=25.0,
                   help="simulated seconds per real second at most (default 25); a busy machine is slower, "
                        "the data are the same")
    d.add_argument("--out", type=Path, default=Path("linecal-out"), help="results directory (default linecal-out)")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--routine", type=Path, default=None, metavar="FILE",
                   help="the stations' routine (a routine TOML; default: the report's, deploy/routine.toml)")
    d.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    d.add_argument("--fault", choices=FAULTS, default=None,
                   help=f"inject a simulator fault into {FAULTY_STATION} (slot {FAULTY_SLOT} for rate-error and "
                        "mounted-rotated); the demo then succeeds when exactly the affected units fail")
    d.add_argument("--console", action="store_true",
                   help="serve the line instead of running it once: the stations wait, idle, for batches started "
                        "from the operator's console, which is served on loopback; prints its URL, until Ctrl-C")
    d.add_argument("--console-port", type=int, default=0, metavar="PORT",
                   help="the console's port with --console (default: a free one)")
    d.add_argument("--metrics", action="store_true",
                   help="with --console: the solver, the results service and the console also serve their "
                        "Prometheus metrics and health endpoints on loopback (free ports; their URLs are printed)")
    d.set_defaults(handler=_run_demo)


def affected_units(fault: str | None, station: str, slots: int) -> set[Unit]:
    """The units a fault injected into ``station`` should make fail: one slot's, or all the gimbal's."""
    from stations.sim.faults import fault_named, fault_slot

    if fault is None:
        return set()
    slot = fault_slot(fault_named(fault, FAULTY_SLOT))
    return {(station, slot)} if slot is not None else {(station, s) for s in range(slots)}


def judge(passed: dict[Unit, bool], affected: set[Unit], fault: str | None) -> tuple[bool, str]:
    """Did the line catch what it should: every unit PASS without a fault; with one, exactly the affected
    units not PASS. Returns the verdict and a sentence saying so."""
    failed = {u for u, ok in passed.items() if not ok}

    def names(units: set[Unit]) -> str:
        return ", ".join(f"{st} slot {slot}" for st, slot in sorted(units)) or "none"

    if fault is None:
        if not failed:
            return True, "all units PASS"
        return False, f"NOT all units passed ({names(failed)}): see the table above"
    if failed == affected:
        return True, (f"fault {fault}: exactly the affected unit(s) ({names(affected)}) did not pass and every "
                      "other unit passed")
    missed, extra = affected - failed, failed - affected
    parts = []
    if missed:
        parts.append(f"not caught: {names(missed)} passed")
    if extra:
        parts.append(f"unaffected unit(s) failed: {names(extra)}")
    return False, f"fault {fault}: {'; '.join(parts)}"


def _bar(frac: float, width: int = 24) -> str:
    n = round(frac * width)
    return "#" * n + "." * (width - n)


def _progress(line: Any, names: list[str], done: threading.Event, tty: bool) -> None:
    last_printed: dict[str, int] = {}
    drawn = 0
    finished = False
    while not finished:
        finished = done.wait(0.25)  # one last drawing after the runs ended
        rows = []
        for n in names:
            st = line.monitor.states.get(n)
            frac = st.progress if st else 0.0
            phase = st.phase if st else "starting"
            pose = f"roll {st.reported.roll_deg:7.1f} tilt {st.reported.tilt_deg:6.1f} pan {st.reported.pan_deg:6.1f}" \
                if st else ""
            rows.append(f"  {n:<10} [{_bar(frac)}] {frac * 100:5.1f}%  {phase:<12} {pose}")
            quarter = int(frac * 4)
            if not tty and last_printed.get(n, -1) < quarter:
                last_printed[n] = quarter
                print(rows[-1], flush=True)
        if tty:
            if drawn:
                sys.stdout.write(f"\x1b[{drawn}F")
            sys.stdout.write("\n".join(r + "\x1b[K" for r in rows) + "\n")
            sys.stdout.flush()
            drawn = len(rows)


def _run_demo(args: argparse.Namespace) -> int:
    import logging

    from linecal.inprocess import InProcessLine
    from shared.wire.results import RunReport
    from stations.sim.faults import fault_named

    if args.stations < 1 or args.slots < 1:
        print("linecal demo: --stations and --slots must be at least 1", file=sys.stderr)
        return 2
    if args.routine is not None:
        from shared.errors import ConfigError
        from stations.routine import load_routine

        try:
            routine_name = load_routine(args.routine).name
        except ConfigError as exc:
            print(f"linecal demo: {exc}", file=sys.stderr)
            return 2
        args.routine = args.routine.resolve()
    else:
        routine_name = "the report's routine"
    if args.console:
        return _serve_console(args)
    # The services log to stdout; in the demo only warnings, so the progress stays readable.
    logging.getLogger().setLevel(logging.INFO if args.verbose else logging.WARNING)
    t_start = time.monotonic()
    fault_note = f", fault {args.fault} in {FAULTY_STATION}" if args.fault else ""
    print(f"linecal demo: {args.stations} station(s) x {args.slots} IMU(s), time scale {args.time_scale:g}x"
          f"{fault_note}, results in {args.out}")
    line = InProcessLine(args.out.resolve(), plots=not args.no_plots)
    try:
        names = [f"gimbal-{i + 1:02d}" for i in range(args.stations)]
        for i, n in enumerate(names):
            faults = [fault_named(args.fault, FAULTY_SLOT)] if args.fault and n == FAULTY_STATION else []
            line.add_station(n, args.slots, args.time_scale, seed=args.seed * 1000 + i, faults=faults,
                             routine_file=args.routine)
        print(f"router on {line.endpoint}; solver and results service up; running {routine_name}, then writing "
              "each fit into its unit and verifying it at poses the fit did not use:")
        done = threading.Event()
        prog = threading.Thread(target=_progress, args=(line, names, done, sys.stdout.isatty()), daemon=True)
        prog.start()
        outcomes = line.run_all(close_after=True)
        done.set()
        prog.join()
        truth_file = args.out / "sim-truth.json"
        line.write_sim_truth(truth_file)
        print("routines done; the solver fits the units, the results service writes records and plots ...",
              flush=True)
        # each run's final report: "filed" once the results service stored every unit, or "failed"; a
        # "fitted" one before it only says the records are on their way
        reports: dict[str, RunReport] = {}
        deadline = time.monotonic() + 60
        while not (len(reports) == len(names) and all(r.final for r in reports.values())) \
                and time.monotonic() < deadline:
            try:
                rep = line.monitor.reports.get(timeout=1.0)
            except queue.Empty:
                continue
            if rep.station not in reports or not reports[rep.station].final:
                reports[rep.station] = rep
        n_units = sum(len(r.units) for r in reports.values())
        delivery = line.solver.delivery
        answered = ("acked", "rejected")
        delivery.wait_until(lambda: sum(delivery.counters[k] for k in answered) >= n_units and not delivery.pending,
                            max(1.0, deadline - time.monotonic()))
        passed, worst = _summary(line, names, outcomes, reports, args.slots)
        _durations(line, names, reports)
        acked = delivery.counters["acked"]  # stored or duplicate
        print(f"\n{acked} calibration record(s) written under {args.out}, the simulator's truth in {truth_file}; "
              f"`linecal results list --out {args.out}` lists them. Took {time.monotonic() - t_start:.1f} s.")
        if worst is not None:
            print(f"largest gain error against the truth: {worst[0] * 100:.3f} % ({worst[1]})")
        ok, message = judge(passed, affected_units(args.fault, FAULTY_STATION, args.slots), args.fault)
        if acked != n_units:
            ok = False
            message += f"; only {acked} of {n_units} fitted unit(s) have a record"
        print(message)
        return 0 if ok else 1
    finally:
        line.close()


def _serve_console(args: argparse.Namespace) -> int:
    """The in-process line in serve mode with the console on, until Ctrl-C (or SIGTERM)."""
    import logging
    import secrets

    from argon2 import PasswordHasher

    from linecal.console.config import ConsoleConfig
    from linecal.console.server import Console
    from linecal.console.users import Accounts, Role, new_account
    from linecal.inprocess import InProcessLine
    from services.metrics.config import MetricsConfig
    from services.results.service import ResultsConfig
    from services.solver.config import SolverConfig
    from shared.bus import BusConfig
    from shared.signals import stop_on_signals
    from stations.sim.faults import fault_named

    logging.getLogger().setLevel(logging.INFO if args.verbose else logging.WARNING)
    stop = stop_on_signals()
    metrics = MetricsConfig(enabled=args.metrics)
    line = InProcessLine(args.out.resolve(), plots=not args.no_plots, serve=True,
                         solver=SolverConfig(grace_s=3.0, metrics=metrics),
                         results_settings=ResultsConfig(metrics=metrics))
    console: Console | None = None
    try:
        names = [f"gimbal-{i + 1:02d}" for i in range(args.stations)]
        # the console first: a station publishes its idle state once, when it starts taking commands
        # a one-time engineer's account, in memory only: gone with this run, printed below
        accounts = Accounts({DEMO_USER: new_account(DEMO_USER, Role.ENGINEER, password := secrets.token_urlsafe(12),
                                                    PasswordHasher())}, hasher=PasswordHasher())
        console = Console(ConsoleConfig(line=line.line, port=args.console_port, bus=BusConfig(connect=[line.endpoint]),
                                        results_dir=args.out.resolve(), slots_per_station=args.slots,
                                        stations=names, metrics=metrics), accounts)
        url = console.start()
        for i, n in enumerate(names):
            faults = [fault_named(args.fault, FAULTY_SLOT)] if args.fault and n == FAULTY_STATION else []
            line.add_station(n, args.slots, args.time_scale, seed=args.seed * 1000 + i, faults=faults,
                             routine_file=args.routine)
        print(f"linecal demo: {args.stations} simulated station(s) x {args.slots} IMU(s) waiting for batches, "
              f"results in {args.out}", flush=True)
        print(f"console: {url}  (Ctrl-C stops the line)", flush=True)
        print(f"log in as: {DEMO_USER} {password}  (a one-time engineer's account of this run, on loopback only)",
              flush=True)
        print(f"router: {line.endpoint}  (line {line.line}); from another shell, e.g.:", flush=True)
        print(f"  linecal command --connect {line.endpoint} --line {line.line} --station {names[0]} home", flush=True)
        served = {"solver": line.solver.endpoint, "results service": line.results.endpoint if line.results else None,
                  "console": console.endpoint}
        for who, endpoint in served.items():
            if endpoint is not None:
                print(f"metrics of the {who}: {endpoint.url}metrics  (and /healthz, /readyz)", flush=True)
        stop.wait()
    finally:
        if console is not None:
            console.close()
        line.close()
    return 0


def failed_checks(line: Any, unit: Any) -> list[str]:
    """The unit's failed checks as ``sensor.check``: from its report, or else from its stored record."""
    from shared.records import SensorCalibration

    if unit.failed_checks:
        return list(unit.failed_checks)
    record = line.results.store.latest(unit.unit_serial) if line.results is not None else None
    if record is None:
        return []
    return [f"{kind}.{c.name}" for kind in ("accel", "mag", "gyro")
            if isinstance(cal := getattr(record, kind), SensorCalibration) for c in cal.checks if not c.passed]


def _verified(line: Any, serial: str) -> str:
    """The stored record's verification at a glance: the worst field-magnitude error of the accelerometer and
    magnetometer (%) and the worst gyro turn error (deg) at the poses the fit did not use."""
    record = line.results.store.latest(serial) if line.results is not None else None
    v = record.verification if record is not None else None
    if v is None or not v.poses:
        return "-" if v is None else f"not verified: {v.reason[:40]}"
    field = max(max(abs(p.accel_magnitude_error_rel), abs(p.mag_magnitude_error_rel)) for p in v.poses)
    turns = [abs(p.move_gyro_deg - p.move_angle_deg) for p in v.poses
             if p.move_gyro_deg is not None and p.move_angle_deg is not None]
    return f"{field * 100:.3f} %, {max(turns):.2f} deg" if turns else f"{field * 100:.3f} %, -"


def _durations(line: Any, names: list[str], reports: dict[str, Any]) -> None:
    """Each filed run's length on its station's (virtual) clock, and the real seconds it waited for the fit."""
    parts = []
    for n in names:
        rep = reports.get(n)
        record = line.results.store.latest(rep.units[0].unit_serial) \
            if rep is not None and rep.units and line.results is not None else None
        if record is None or record.cycle_s is None:
            continue
        wait = record.verification.fit_wait_s if record.verification is not None else None
        parts.append(f"{n} {record.cycle_s:.1f} s" + (f" (+{wait:.1f} s)" if wait is not None else ""))
    if parts:
        print("\nruns on the stations' clocks (simulated time; in brackets the real seconds each waited, gimbal "
              "still, for its fit before verifying): " + ", ".join(parts))


def _summary(line: Any, names: list[str], outcomes: dict[str, Any], reports: dict[str, Any],
             slots: int) -> tuple[dict[Unit, bool], tuple[float, str] | None]:
    """Print one row per unit; returns whether each unit passed and the largest gain error (with where)."""
    from shared.records import Verdict

    print(f"\n{'unit':<22}{'station':<11}{'verdict':<8}{'accel gain (mm/s^2/count)':<28}"
          f"{'gyro gain (mdps/count)':<26}{'accel rms (m/s^2)':>18}{'max gain err vs truth':>23}"
          f"{'verified |c| err, turn err':>28}")
    passed: dict[Unit, bool] = {}
    worst: tuple[float, str] | None = None
    for n in names:
        rep = reports.get(n)
        if rep is None or rep.status != "filed":
            reason = rep.reason if rep else outcomes[n].reason or "no report from the solver"
            print(f"{'-':<22}{n:<11}{'ERROR':<8}run failed: {reason}")
            passed.update({(n, s): False for s in range(slots)})
            continue
        world = line.stations[n].world
        for u in rep.units:
            truth = world.truth[u.slot]
            errs = []
            for kind, gain, t in (("accel", u.accel_gain, truth.accel), ("gyro", u.gyro_gain, truth.gyro),
                                  ("mag", u.mag_gain, truth.mag)):
                if gain is not None and None not in gain:
                    err = np.abs(np.array(gain) / np.diag(t.K) - 1)
                    errs.append(float(err.max()))
                    if worst is None or errs[-1] > worst[0]:
                        worst = (errs[-1], f"{u.unit_serial} {kind} {'xyz'[int(err.argmax())]}")
            a = " ".join(f"{g * 1e3:.4f}" for g in u.accel_gain) if u.accel_gain else "-"
            g = " ".join(f"{x * 1e3:.3f}" for x in u.gyro_gain if x is not None) if u.gyro_gain else "-"
            rms = f"{u.accel_rms:.4f}" if u.accel_rms is not None else "-"
            err_text = f"{max(errs) * 100:.3f} %" if len(errs) == 3 else "-"
            print(f"{u.unit_serial:<22}{n:<11}{u.verdict.value:<8}{a:<28}{g:<26}{rms:>18}{err_text:>23}"
                  f"{_verified(line, u.unit_serial):>28}")
            passed[(n, u.slot)] = u.verdict is Verdict.PASS
            if u.verdict is not Verdict.PASS:
                checks = failed_checks(line, u)
                if checks:
                    print(f"{'':<41}failed checks: {', '.join(checks)}")
                for r in u.reasons:
                    print(f"{'':<41}{r}")
        for s in range(slots):
            passed.setdefault((n, s), False)  # a unit the report left out did not pass
    return passed, worst
