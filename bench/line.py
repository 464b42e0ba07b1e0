"""The line under load: N stations' traffic through one router into the solver and results services.

One simulated station run is recorded once (its sample blocks and events, exactly as a station publishes
them; the report's routine without its verification, so that the solver files each run once it is fitted);
then N replayers publish it at the same time, each as its own station with its own run and unit, at the
report's 256 Hz times ``--time-scale``. Router, solver and results run as separate processes, as on a line.
Printed per N: samples per second delivered (and the ratio to N times the single-station rate measured in
the same run), runs filed and failed, the *fit latency*, from a run's end published to the solver's fit
back on the bus (``fitted``: what a station waits for, gimbal still, before it verifies), and the filing
latency to the run's ``filed`` report (median and 99th percentile of each), the CPU share of every
process, and its resident memory at its peak during the runs and ``--idle-s`` after the last run was filed
(memory given back, or not).

    python -m bench.line [--stations 1 16 64] [--time-scale 20] [--stagger-s 0]
"""

from __future__ import annotations

import argparse
import json
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bench.procstat import sample
from linecal.netutil import free_loopback_endpoint
from shared.bus import BusConfig, open_session
from shared.wire.keys import LineKeys
from shared.wire.messages import EVENT, RunCompleted, RunStarted
from shared.wire.results import RunReport
from shared.wire.samples import decode_block, encode_block
from stations.config import MaestroConfig, SlotConfig, StationConfig
from stations.routine import load_routine
from stations.runner import build_station
from stations.sim.world import SimConfig

LINE = "bench"
ROOT = Path(__file__).resolve().parents[1]


def routine_without_verification(tmp: Path) -> Path:
    """The shipped routine with its ``[verify]`` table cut: the replayed runs are filed once fitted."""
    text = (ROOT / "deploy" / "routine.toml").read_text().split("\n[verify]")[0]
    path = tmp / "routine.toml"
    path.write_text(text)
    if load_routine(path).verify is not None:
        raise RuntimeError(f"{path}: the routine still verifies")
    return path


def record_run(time_scale: float, tmp: Path) -> list[tuple[float, str, bytes]]:
    """One station run as (sim time offset s, 'samples'|'events', payload), in publishing order."""
    ep = free_loopback_endpoint()
    router = open_session(BusConfig(mode="router", listen=[ep]))
    listener = open_session(BusConfig(connect=[ep]))
    keys = LineKeys(LINE)
    got: queue.Queue[tuple[float, str, bytes]] = queue.Queue()
    t0 = time.monotonic()

    def keep(kind: str) -> Callable[[zenoh.Sample], None]:
        return lambda s: got.put(((time.monotonic() - t0) * time_scale, kind, s.payload.to_bytes()))

    subs = [listener.declare_subscriber(keys.all_stations(k), keep(k)) for k in ("samples", "events")]
    token = listener.liveliness().declare_token(keys.solver_alive("recorder"))
    cfg = StationConfig(station="rec", line=LINE, bus=BusConfig(connect=[ep]),
                        maestro=MaestroConfig(port="linecalsim://rec/maestro", timeout_s=1.0),
                        slots=[SlotConfig(slot=0, port="linecalsim://rec/imu0")],
                        routine_file=routine_without_verification(tmp),
                        simulator=SimConfig(time_scale=time_scale, seed=7))
    st = build_station(cfg)
    st.run(0)
    st.close()
    out: list[tuple[float, str, bytes]] = []
    blocks_due: int | None = None  # the run's end says how many sample blocks it published
    while blocks_due is None or sum(k == "samples" for _, k, _ in out) < blocks_due:
        item = got.get(timeout=10)  # the end may overtake its last block: they travel on different keys
        out.append(item)
        if item[1] == "events" and isinstance(end := EVENT.validate_json(item[2]), RunCompleted):
            blocks_due = sum(end.blocks.values())
    for s in subs:
        s.undeclare()
    token.undeclare()
    listener.close()
    router.close()
    return out


Recording = list[tuple[float, str, bytes]]


def retarget(rec: Recording, station: str, run_id: str, serial: str) -> Recording:
    """The recorded run as if station ``station`` had made it for unit ``serial``."""
    out = []
    for t, kind, payload in rec:
        if kind == "samples":
            h, seq, data = decode_block(payload)
            h2 = h.model_copy(update={"station": station, "run_id": run_id, "unit_serial": serial})
            out.append((t, kind, encode_block(h2, seq, data)))
        else:
            ev = EVENT.validate_json(payload)
            upd: dict[str, object] = {"run_id": run_id}
            if isinstance(ev, RunStarted):
                upd.update(station=station, slots=[ev.slots[0].model_copy(update={"unit_serial": serial})])
            ev2 = ev.model_copy(update=upd)
            out.append((t, kind, ev2.model_dump_json().encode()))
    return out


class Reports:
    """The solver's reports as a station hears them: when each run's fit (``fitted``) and final word came."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.fitted: dict[str, float] = {}
        self.final: dict[str, tuple[float, str]] = {}
        self.reasons: dict[str, int] = {}  # why runs failed, and how many
        self.all_final = threading.Event()
        self.expected = 0

    def on_report(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        rep = RunReport.model_validate_json(sample.payload.to_bytes())
        with self.lock:
            if rep.status == "fitted" or rep.final:
                self.fitted.setdefault(rep.station, now)  # a run failed unfitted hears its final word as its fit
            if rep.final:
                self.final.setdefault(rep.station, (now, rep.status))
                if rep.status == "failed":
                    reason = rep.reason.replace(rep.station, "<station>").replace(rep.run_id, "<run>")[:300]
                    self.reasons[reason] = self.reasons.get(reason, 0) + 1
                if len(self.final) >= self.expected:
                    self.all_final.set()


def replay(session: zenoh.Session, station: str, msgs: list[tuple[float, str, bytes]], time_scale: float,
           start: float, done: dict[str, float], samples: list[int], reports: Reports, wait_s: float) -> None:
    keys = LineKeys(LINE)
    pubs = {k: session.declare_publisher(keys.station(station, k), congestion_control=zenoh.CongestionControl.BLOCK)
            for k in ("samples", "events")}
    token = session.liveliness().declare_token(keys.station(station, "alive"))
    n = 0
    for t, kind, payload in msgs:
        delay = start + t / time_scale - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing the replay at the station's own rate
        pubs[kind].put(payload)
        if kind == "samples":
            n += decode_block(payload)[0].count
    done[station] = time.monotonic()
    samples.append(n)
    # a station stays on the bus until its run's final word, as a real one does (it leaves on no account sooner)
    reports.all_final.wait(wait_s)
    token.undeclare()


def quantiles(values: list[float]) -> tuple[float, float]:
    """Median and 99th percentile (nan when empty)."""
    if not values:
        return float("nan"), float("nan")
    v = sorted(values)
    return v[len(v) // 2], v[min(len(v) - 1, int(0.99 * len(v)))]


def proc(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "linecal", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


LOGS: dict[int, list[str]] = {}


def wait_line(p: subprocess.Popen[str], text: str) -> None:
    """Wait for a log line; then keep draining the process's output (kept for a failure report)."""
    assert p.stdout is not None
    log = LOGS.setdefault(p.pid, [])
    for line in p.stdout:
        log.append(line)
        if text in line:
            threading.Thread(target=lambda: log.extend(p.stdout), daemon=True).start()  # type: ignore[arg-type]
            return
    raise RuntimeError(f"process ended before {text!r}: {''.join(log[-10:])}")


@dataclass(frozen=True)
class Row:
    n: int
    samples_per_s: float
    runs_filed: int
    runs_failed: int
    fit: tuple[float, float]  # median, p99 (s)
    filed: tuple[float, float]
    cpu: dict[str, float]  # share of one core
    peak: dict[str, float]  # MiB
    idle: dict[str, float]


def run_n(n: int, rec: list[tuple[float, str, bytes]], time_scale: float, tmp: Path, idle_s: float,
          stagger_s: float = 0.0, wait_s: float = 180.0) -> Row:
    ep = free_loopback_endpoint()
    out = tmp / f"results-{n}"
    solver_cfg = tmp / f"solver-{n}.toml"
    solver_cfg.write_text(f'line = "{LINE}"\n[bus]\nconnect = ["{ep}"]\n')  # the solver's defaults
    results_cfg = tmp / f"results-{n}.toml"
    results_cfg.write_text(f'line = "{LINE}"\nout = "{out}"\nplots = false\n[bus]\nconnect = ["{ep}"]\n')
    router = proc("router", "--listen", ep)
    wait_line(router, "router ready")
    results = proc("results", "--config", str(results_cfg))
    solver = proc("solver", "--config", str(solver_cfg))
    wait_line(results, "results service ready")
    wait_line(solver, "ready: line")
    session = open_session(BusConfig(connect=[ep]))
    reports = Reports()
    reports.expected = n
    sub = session.declare_subscriber(LineKeys(LINE).solver_reports, reports.on_report)
    procs = {"router": router, "solver": solver, "results": results}
    before = {k: sample(p.pid) for k, p in procs.items()}
    peak = {k: s.rss_mib for k, s in before.items()}
    runs = {f"st{i:03d}": retarget(rec, f"st{i:03d}", f"st{i:03d}-bench-run", f"UNIT-{i:03d}") for i in range(n)}
    done: dict[str, float] = {}
    counts: list[int] = []
    start = time.monotonic() + 0.5
    # station i starts i/n of the stagger later (0: every run at once, their ends together: the worst case)
    threads = [threading.Thread(target=replay, args=(session, s, m, time_scale, start + i * stagger_s / n, done,
                                                     counts, reports, wait_s))
               for i, (s, m) in enumerate(runs.items())]
    for t in threads:
        t.start()
    # resident memory sampled while the runs go on (the peak is what a line server must hold)
    while not reports.all_final.wait(0.1) and any(t.is_alive() for t in threads):
        for k, p in procs.items():
            peak[k] = max(peak[k], sample(p.pid).rss_mib)
    for t in threads:
        t.join()
    t_pub = max(done.values()) - start
    ended = {k: sample(p.pid) for k, p in procs.items()}
    for k in procs:
        peak[k] = max(peak[k], ended[k].rss_mib)
    wall = time.monotonic() - start
    reports.all_final.wait(0)
    time.sleep(idle_s)  # the line idle after its last run: what memory does each service give back?
    idle = {k: sample(p.pid) for k, p in procs.items()}
    status = {}
    for reply in session.get(LineKeys(LINE).solver_status, timeout=5):
        if reply.ok is not None:
            status = json.loads(reply.ok.payload.to_bytes())
    sub.undeclare()
    session.close()
    for p in procs.values():
        p.terminate()
        p.wait(timeout=20)
    with reports.lock:
        fit = [reports.fitted[s] - done[s] for s in done if s in reports.fitted]
        filed = [t - done[s] for s, (t, st) in reports.final.items() if st == "filed" and s in done]
        failed = sum(st != "filed" for _, st in reports.final.values())
    if len(filed) < n:
        print(f"  filed {len(filed)} of {n}; solver log tail:\n" + "".join(LOGS[solver.pid][-8:]))
        for reason, count in reports.reasons.items():
            print(f"  {count} failed: {reason}")
    if status.get("assembler", {}).get("duplicate_blocks"):
        print(f"  duplicate blocks: {status['assembler']['duplicate_blocks']}")
    return Row(n, sum(counts) / t_pub, len(filed), failed, quantiles(fit), quantiles(filed),
               {k: (ended[k].cpu_s - before[k].cpu_s) / wall for k in procs}, peak,
               {k: idle[k].rss_mib for k in procs})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stations", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--time-scale", type=float, default=20.0)
    parser.add_argument("--stagger-s", type=float, default=0.0, help="spread the stations' starts over this "
                        "many real seconds, as a line's independent cycles are (default 0: all at once)")
    parser.add_argument("--idle-s", type=float, default=5.0, help="how long the line idles after its last run "
                        "before its memory is read again (default 5 s)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="linecal-bench-"))
    rows = []
    try:
        print("recording one simulated station run (the report's routine without verification, 256 Hz) ...",
              flush=True)
        rec = record_run(25.0, tmp)
        n_samples = sum(decode_block(p)[0].count for _, k, p in rec if k == "samples")
        print(f"  {n_samples} samples, {sum(k == 'samples' for _, k, _ in rec)} blocks, "
              f"{sum(k == 'events' for _, k, _ in rec)} events, {rec[-1][0]:.0f} s of station time")
        for n in args.stations:
            print(f"N = {n} station(s) at {args.time_scale:g}x, starts spread over {args.stagger_s:g} s ...",
                  flush=True)
            rows.append(run_n(n, rec, args.time_scale, tmp, args.idle_s, args.stagger_s))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0].samples_per_s / rows[0].n
    print(f"\n{'N':>4}{'samples/s':>11}{'vs N x N=' + str(rows[0].n):>11}{'filed':>7}{'failed':>7}"
          f"{'fit med':>9}{'p99':>7}{'filed med':>11}{'p99':>7}   CPU router/solver/results"
          f"   MiB peak router/solver/results   MiB idle after")
    for r in rows:
        cpu, peak, idle = r.cpu, r.peak, r.idle
        print(f"{r.n:>4}{r.samples_per_s:>11.0f}{r.samples_per_s / (base * r.n):>10.2f}x"
              f"{r.runs_filed:>7}{r.runs_failed:>7}{r.fit[0]:>8.2f}s{r.fit[1]:>6.2f}s"
              f"{r.filed[0]:>10.2f}s{r.filed[1]:>6.2f}s"
              f"   {cpu['router']:.2f} / {cpu['solver']:.2f} / {cpu['results']:.2f}"
              f"{'':>10}{peak['router']:.0f} / {peak['solver']:.0f} / {peak['results']:.0f}"
              f"{'':>15}{idle['router']:.0f} / {idle['solver']:.0f} / {idle['results']:.0f}")
    print("\nfit: from a run's end published to the solver's fit on the bus (what a station waits for before it "
          "verifies); filed: to its final report. Memory: resident set, peak while the runs went on, and "
          f"{args.idle_s:g} s after the last was filed.")


if __name__ == "__main__":
    main()
