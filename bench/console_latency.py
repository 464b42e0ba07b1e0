"""How soon the console shows a batch once its records are stored: a line in this process (router, solver,
results, simulated stations) with the console serving on loopback; each run is started by a start command
and followed on the console's event stream, as a page follows it.

Per run: the delay from the last record of the batch written to disk (its ``calibration.json``) to the
console's first snapshot that shows the batch done, against the baseline measured in the same run, the delay
from the same moment to a plain bus subscriber hearing the solver's ``filed`` report (the console can be no
sooner than that); printed with their ratio.

    python -m bench.console_latency [--runs 5] [--time-scale 40]
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import tempfile
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

import httpx

from linecal.console.config import ConsoleConfig
from linecal.console.server import Console
from linecal.inprocess import InProcessLine
from shared.bus import BusConfig
from shared.wire.commands import StartCommand
from shared.wire.results import RunReport

STATION = "gimbal-01"


def _follow(url: str, out: queue.Queue[tuple[float, dict[str, Any]]]) -> None:
    with httpx.Client(base_url=url, timeout=httpx.Timeout(30, read=None)) as http, \
            http.stream("GET", "/api/events") as stream, suppress(httpx.HTTPError):
        for line in stream.iter_lines():
            if line.startswith("data: "):
                out.put((time.time(), json.loads(line[6:])))


def _done(snap: dict[str, Any], run_id: str) -> bool:
    card = next((c for c in snap["stations"] if c["station"] == STATION), {})
    return bool(card.get("run_id") == run_id and card.get("run_status") == "done")


def _stored_at(out: Path, serials: dict[str, str], run_id: str) -> float:
    return max((out / serial / run_id / "calibration.json").stat().st_mtime for serial in serials.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--time-scale", type=float, default=40.0)
    args = ap.parse_args()
    shown: list[float] = []
    heard: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "results"
        line = InProcessLine(out, serve=True, plots=False)
        console = Console(ConsoleConfig(line=line.line, port=0, bus=BusConfig(connect=[line.endpoint]),
                                        results_dir=out, stations=[STATION]), None)  # loopback, no logins
        try:
            url = console.start()
            line.add_station(STATION, slots=2, time_scale=args.time_scale, seed=7)
            snaps: queue.Queue[tuple[float, dict[str, Any]]] = queue.Queue()
            threading.Thread(target=_follow, args=(url, snaps), daemon=True).start()
            filed: queue.Queue[tuple[float, RunReport]] = queue.Queue()
            watcher = line.session()
            sub = watcher.declare_subscriber(line.keys.solver_reports, lambda s: filed.put(
                (time.time(), RunReport.model_validate_json(s.payload.to_bytes()))))
            for i in range(args.runs):
                serials = {"0": f"LAT-{i}-0", "1": f"LAT-{i}-1"}
                reply = line.send(STATION, StartCommand(serials=serials))
                assert reply.accepted and reply.run_id, reply
                while True:
                    at, rep = filed.get(timeout=600)
                    if rep.run_id == reply.run_id and rep.final:
                        break
                while True:
                    seen_at, snap = snaps.get(timeout=600)
                    if _done(snap, reply.run_id):
                        break
                stored = _stored_at(out, serials, reply.run_id)
                heard.append(at - stored)
                shown.append(seen_at - stored)
                print(f"run {i + 1}: shown {shown[-1]:.3f} s after stored, bus heard {heard[-1]:.3f} s", flush=True)
            sub.undeclare()
        finally:
            console.close()
            line.close()
    med_shown, med_heard = statistics.median(shown), statistics.median(heard)
    print(f"console shows a batch {med_shown:.3f} s (median of {args.runs}; max {max(shown):.3f} s) after its last "
          f"record is stored; a bus subscriber hears it filed after {med_heard:.3f} s; ratio "
          f"{med_shown / max(med_heard, 1e-3):.1f}x")


if __name__ == "__main__":
    main()
