"""The simulated line under load: ``linecal demo`` alone and beside busy processes, same seed.

Simulated time is the station agents' own (a virtual clock), so a busy machine may only make the demo
slower: the records must be the same digits, and the gains as close to the simulator's truth. Reports
the wall time and peak resident memory of the demo, the largest gain error against
``<out>/sim-truth.json`` and whether the busy run's gains equal the quiet run's.

    python -m bench.sim_load [--stations 2] [--slots 2] [--busy 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.procstat import sample

BUSY = "while True: pass"


def gains(out: Path) -> dict[str, dict[str, list[float]]]:
    found = {}
    for f in sorted(out.glob("*/*/calibration.json")):
        rec = json.loads(f.read_text())
        found[rec["unit_serial"]] = {k: rec[k]["gain"] for k in ("accel", "mag", "gyro")}
    return found


def largest_error(out: Path) -> float:
    truth = json.loads((out / "sim-truth.json").read_text())
    return max(float(np.max(np.abs(np.array(g[k], dtype=float) / np.diag(truth[s][k]["gain"]) - 1)))
               for s, g in gains(out).items() for k in g)


def run_demo(out: Path, stations: int, slots: int) -> tuple[float, float, int]:
    """Wall time (s), peak RSS (MiB) and exit status of one demo."""
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "linecal", "demo", "--stations", str(stations), "--slots", str(slots),
                          "--no-plots", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    peak = 0.0
    done = threading.Event()

    def watch() -> None:
        nonlocal peak
        while not done.wait(0.2):
            try:
                peak = max(peak, sample(p.pid).rss_mib)
            except OSError:
                return

    w = threading.Thread(target=watch, daemon=True)
    w.start()
    code = p.wait()
    done.set()
    w.join()
    return time.monotonic() - t0, peak, code


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stations", type=int, default=2)
    parser.add_argument("--slots", type=int, default=2)
    parser.add_argument("--busy", type=int, default=3, help="busy processes beside the loaded run")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        quiet, busy = Path(tmp, "quiet"), Path(tmp, "busy")
        q = run_demo(quiet, args.stations, args.slots)
        hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(args.busy)]
        try:
            b = run_demo(busy, args.stations, args.slots)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        print(f"linecal demo --stations {args.stations} --slots {args.slots} --no-plots")
        print(f"{'':<22}{'wall s':>8}{'peak RSS MiB':>14}{'exit':>6}{'largest gain error':>20}")
        for name, (wall, rss, code), out in (("quiet", q, quiet), (f"{args.busy} busy processes", b, busy)):
            print(f"{name:<22}{wall:>8.1f}{rss:>14.0f}{code:>6}{largest_error(out) * 100:>19.3f}%")
        same = gains(quiet) == gains(busy)
        print(f"busy / quiet wall time {b[0] / q[0]:.2f}x; gains identical: {'yes' if same else 'NO'}")
        return 0 if same and q[2] == b[2] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
