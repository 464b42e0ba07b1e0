"""The line under load: N stations' traffic through one router into the solver and results services.

One simulated station run is recorded once (its sample blocks and events, exactly as a station publishes
them); then N replayers publish it at the same time, each as its own station with its own run and unit,
at the report's 256 Hz times ``--time-scale``. Router, solver and results run as separate processes, as
on a line. Printed per N: samples per second delivered (and the ratio to N times the single-station
rate measured in the same run), lost blocks and failed runs, the latency from a run's last sample to its
``calibration.json`` on disk (median and 99th percentile), and CPU and memory of every process.

    python bench/line.py [--stations 1 4 16 64] [--time-scale 20]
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
from pathlib import Path

import zenoh

from bench.procstat import sample
from linecal.netutil import free_loopback_endpoint
from shared.bus import BusConfig, open_session
from shared.wire.keys import LineKeys
from shared.wire.messages import EVENT, RunCompleted, RunStarted
from shared.wire.samples import decode_block, encode_block
from stations.config import MaestroConfig, SlotConfig, StationConfig
from stations.runner import build_station
from stations.sim.world import SimConfig

LINE = "bench"


def record_run(time_scale: float) -> list[tuple[float, str, bytes]]:
    """One station run as (sim time offset s, 'samples'|'events', payload), in publishing order."""
    ep = free_loopback_endpoint()
    router = open_session(BusConfig(mode="router", listen=[ep]))
    listener = open_session(BusConfig(connect=[ep]))
    keys = LineKeys(LINE)
    got: queue.Queue[tuple[float, str, bytes]] = queue.Queue()
    t0 = time.monotonic()
    subs = [listener.declare_subscriber(keys.all_stations(k), lambda s, k=k: got.put(
        ((time.monotonic() - t0) * time_scale, k, s.payload.to_bytes()))) for k in ("samples", "events")]
    token = listener.liveliness().declare_token(keys.solver_alive("recorder"))
    cfg = StationConfig(station="rec", line=LINE, bus=BusConfig(connect=[ep]),
                        maestro=MaestroConfig(port="linecalsim://rec/maestro", timeout_s=1.0),
                        slots=[SlotConfig(slot=0, port="linecalsim://rec/imu0")],
                        simulator=SimConfig(time_scale=time_scale, seed=7))
    st = build_station(cfg)
    st.run(0)
    st.close()
    out: list[tuple[float, str, bytes]] = []
    while True:
        item = got.get(timeout=10)
        out.append(item)
        if item[1] == "events" and isinstance(EVENT.validate_json(item[2]), RunCompleted):
            break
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


def replay(session: zenoh.Session, station: str, msgs: list[tuple[float, str, bytes]], time_scale: float,
           start: float, done: dict[str, float], samples: list[int]) -> None:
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
    token.undeclare()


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


def run_n(n: int, rec: list[tuple[float, str, bytes]], time_scale: float, tmp: Path) -> dict[str, object]:
    ep = free_loopback_endpoint()
    out = tmp / f"results-{n}"
    solver_cfg = tmp / f"solver-{n}.toml"
    solver_cfg.write_text(f'line = "{LINE}"\nbatch_window_s = 0.2\n[bus]\nconnect = ["{ep}"]\n')
    results_cfg = tmp / f"results-{n}.toml"
    results_cfg.write_text(f'line = "{LINE}"\nout = "{out}"\nplots = false\n[bus]\nconnect = ["{ep}"]\n')
    router = proc("router", "--listen", ep)
    wait_line(router, "router ready")
    results = proc("results", "--config", str(results_cfg))
    solver = proc("solver", "--config", str(solver_cfg))
    wait_line(results, "results service ready")
    wait_line(solver, "ready: line")
    session = open_session(BusConfig(connect=[ep]))
    procs = {"router": router, "solver": solver, "results": results}
    before = {k: sample(p.pid) for k, p in procs.items()}
    runs = {f"st{i:03d}": retarget(rec, f"st{i:03d}", f"st{i:03d}-bench-run", f"UNIT-{i:03d}") for i in range(n)}
    done: dict[str, float] = {}
    counts: list[int] = []
    start = time.monotonic() + 0.5
    threads = [threading.Thread(target=replay, args=(session, s, m, time_scale, start, done, counts))
               for s, m in runs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    t_pub = max(done.values()) - start
    latencies = []
    deadline = time.monotonic() + 120
    pending = {s: out / f"UNIT-{s[2:]}" / f"{s}-bench-run" / "calibration.json" for s in runs}
    while pending and time.monotonic() < deadline:
        for s, path in list(pending.items()):
            if path.exists():
                latencies.append(time.monotonic() - done[s])
                del pending[s]
        time.sleep(0.005)  # the benchmark polls the disk; the latency resolution is 5 ms
    status = {}
    for reply in session.get(LineKeys(LINE).solver_status, timeout=5):
        if reply.ok is not None:
            status = json.loads(reply.ok.payload.to_bytes())
    after = {k: sample(p.pid) for k, p in procs.items()}
    wall = time.monotonic() - start
    session.close()
    for p in procs.values():
        p.terminate()
        p.wait(timeout=20)
    latencies.sort()
    if pending:
        print("  not written:", len(pending), "; solver log tail:\n" + "".join(LOGS[solver.pid][-8:]))
    return {
        "n": n, "samples_per_s": sum(counts) / t_pub, "runs_written": len(latencies),
        "runs_failed": status.get("runs_failed"),
        "duplicate_blocks": status.get("assembler", {}).get("duplicate_blocks"),
        "lat_median": latencies[len(latencies) // 2] if latencies else float("nan"),
        "lat_p99": latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))] if latencies else float("nan"),
        "cpu": {k: (after[k].cpu_s - before[k].cpu_s) / wall for k in procs},
        "rss": {k: after[k].rss_mib for k in procs},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stations", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--time-scale", type=float, default=20.0)
    args = parser.parse_args()
    print("recording one simulated station run (report's routine, 256 Hz) ...", flush=True)
    rec = record_run(25.0)
    n_samples = sum(decode_block(p)[0].count for _, k, p in rec if k == "samples")
    print(f"  {n_samples} samples, {sum(k == 'samples' for _, k, _ in rec)} blocks, "
          f"{sum(k == 'events' for _, k, _ in rec)} events, {rec[-1][0]:.0f} s of station time")
    tmp = Path(tempfile.mkdtemp(prefix="linecal-bench-"))
    rows = []
    try:
        for n in args.stations:
            print(f"N = {n} station(s) at {args.time_scale:g}x ...", flush=True)
            rows.append(run_n(n, rec, args.time_scale, tmp))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]["samples_per_s"] / rows[0]["n"]  # type: ignore[operator]
    print(f"\n{'N':>4}{'samples/s':>12}{'vs N x N=' + str(rows[0]['n']):>12}{'written':>9}{'failed':>8}"
          f"{'latency med':>13}{'p99':>8}   CPU share (router/solver/results)   RSS MiB (router/solver/results)")
    for r in rows:
        cpu, rss = r["cpu"], r["rss"]  # type: ignore[index]
        print(f"{r['n']:>4}{r['samples_per_s']:>12.0f}{r['samples_per_s'] / (base * r['n']):>11.2f}x"  # type: ignore[operator]
              f"{r['runs_written']:>9}{r['runs_failed']!s:>8}{r['lat_median']:>12.2f}s{r['lat_p99']:>7.2f}s"
              f"   {cpu['router']:.2f} / {cpu['solver']:.2f} / {cpu['results']:.2f}"  # type: ignore[index]
              f"{'':>20}{rss['router']:.0f} / {rss['solver']:.0f} / {rss['results']:.0f}")  # type: ignore[index]


if __name__ == "__main__":
    main()
