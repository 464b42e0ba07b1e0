"""``linecal demo``: a whole line in one process, with live progress and a summary against the truth."""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def register(sub: Any) -> None:
    d = sub.add_parser("demo", help="run a simulated line in-process: router, stations, solver, results")
    d.add_argument("--stations", type=int, default=4, help="simulated gimbals (default 4)")
    d.add_argument("--slots", type=int, default=2, help="IMUs per gimbal (default 2)")
    d.add_argument("--time-scale", type=float, default=25.0, help="simulated seconds per real second (default 25)")
    d.add_argument("--out", type=Path, default=Path("linecal-out"), help="results directory (default linecal-out)")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    d.set_defaults(handler=_run_demo)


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
    from shared.records import Verdict
    from shared.wire.results import RunReport

    if args.stations < 1 or args.slots < 1:
        print("linecal demo: --stations and --slots must be at least 1", file=sys.stderr)
        return 2
    # The services log to stdout; in the demo only warnings, so the progress stays readable.
    logging.getLogger().setLevel(logging.INFO if args.verbose else logging.WARNING)
    t_start = time.monotonic()
    print(f"linecal demo: {args.stations} station(s) x {args.slots} IMU(s), time scale {args.time_scale:g}x, "
          f"results in {args.out}")
    line = InProcessLine(args.out.resolve(), plots=not args.no_plots)
    try:
        names = [f"gimbal-{i + 1:02d}" for i in range(args.stations)]
        for i, n in enumerate(names):
            line.add_station(n, args.slots, args.time_scale, seed=args.seed * 1000 + i)
        print(f"router on {line.endpoint}; solver and results service up; running the report's routine:")
        done = threading.Event()
        prog = threading.Thread(target=_progress, args=(line, names, done, sys.stdout.isatty()), daemon=True)
        prog.start()
        outcomes = line.run_all(close_after=True)
        done.set()
        prog.join()
        print("routines done; the solver fits the units, the results service writes records and plots ...",
              flush=True)
        reports: dict[str, RunReport] = {}
        deadline = time.monotonic() + 60
        while len(reports) < len(names) and time.monotonic() < deadline:
            try:
                rep = line.monitor.reports.get(timeout=1.0)
            except queue.Empty:
                continue
            reports[rep.station] = rep
        n_units = sum(len(r.units) for r in reports.values())
        delivery = line.solver.delivery
        answered = ("acked", "rejected")
        delivery.wait_until(lambda: sum(delivery.counters[k] for k in answered) >= n_units and not delivery.pending,
                            max(1.0, deadline - time.monotonic()))
        ok = _summary(line, names, outcomes, reports)
        acked = delivery.counters["acked"]  # stored or duplicate
        print(f"\n{acked} calibration record(s) written under {args.out}; "
              f"`linecal results list --out {args.out}` lists them. Took {time.monotonic() - t_start:.1f} s.")
        all_pass = ok and acked == args.stations * args.slots and all(
            u.verdict is Verdict.PASS for r in reports.values() for u in r.units)
        print("all units PASS" if all_pass else "NOT all units passed: see the table above")
        return 0 if all_pass else 1
    finally:
        line.close()


def _summary(line: Any, names: list[str], outcomes: dict[str, Any], reports: dict[str, Any]) -> bool:
    print(f"\n{'unit':<22}{'station':<11}{'verdict':<8}{'accel gain (mm/s^2/count)':<28}"
          f"{'gyro gain (mdps/count)':<26}{'accel rms':>10}{'max gain err vs truth':>23}")
    ok = True
    for n in names:
        rep = reports.get(n)
        if rep is None or rep.status != "fitted":
            ok = False
            reason = rep.reason if rep else outcomes[n].reason or "no report from the solver"
            print(f"{'-':<22}{n:<11}{'ERROR':<8}{reason}")
            continue
        world = line.stations[n].world
        for u in rep.units:
            truth = world.truth[u.slot]
            errs = []
            for gain, t in ((u.accel_gain, truth.accel), (u.gyro_gain, truth.gyro), (u.mag_gain, truth.mag)):
                if gain is not None and None not in gain:
                    errs.append(np.max(np.abs(np.array(gain) / np.diag(t.K) - 1)))
            a = " ".join(f"{g * 1e3:.4f}" for g in u.accel_gain) if u.accel_gain else "-"
            g = " ".join(f"{x * 1e3:.3f}" for x in u.gyro_gain if x is not None) if u.gyro_gain else "-"
            rms = f"{u.accel_rms:.4f}" if u.accel_rms is not None else "-"
            err = f"{max(errs) * 100:.3f} %" if len(errs) == 3 else "-"
            print(f"{u.unit_serial:<22}{n:<11}{u.verdict.value:<8}{a:<28}{g:<26}{rms:>10}{err:>23}")
            for r in u.reasons:
                print(f"{'':<41}{r}")
    return ok
