"""Resident memory and CPU share of one station agent streaming 4 IMU slots at 256 Hz, in real time.

The fake Maestro and IMUs run in their own process (``linecal sim serve``) on pseudo-terminals, so the
station process holds only what a station PC runs: the real serial drivers, the adapters, the routine and
the Zenoh publisher. Baseline in the same run: an idle Python process with the same imports (the
interpreter, numpy, pydantic and Zenoh loaded, nothing streaming).

    python bench/station_footprint.py [--seconds 30]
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

from bench.procstat import sample
from linecal.netutil import free_loopback_endpoint
from shared.bus import BusConfig, open_session
from shared.wire.keys import LineKeys

STATION = """
station = "footprint"
line = "bench"
[bus]
connect = ["{ep}"]
[maestro]
port = "{maestro}"
{slots}
[simulator]
seed = 3
time_scale = 1.0
"""
SLOT = '[[slots]]\nslot = {i}\nport = "{port}"\nadapter = {{ kind = "{kind}" }}\n'


def measure(pid: int, seconds: float) -> tuple[float, float]:
    a, t0 = sample(pid), time.monotonic()
    peak = a.rss_mib
    end = t0 + seconds
    while time.monotonic() < end:
        time.sleep(0.5)  # sampling interval of the measurement
        peak = max(peak, sample(pid).rss_mib)
    b = sample(pid)
    return (b.cpu_s - a.cpu_s) / (time.monotonic() - t0), peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="linecal-footprint-"))
    ep = free_loopback_endpoint()
    router = open_session(BusConfig(mode="router", listen=[ep]))
    token = router.liveliness().declare_token(LineKeys("bench").solver_alive("footprint"))
    sim_cfg = tmp / "sim.toml"
    slots = "".join(SLOT.format(i=i, port=f"linecalsim://footprint/imu{i}", kind="line" if i % 2 == 0 else "framed")
                    for i in range(4))
    sim_cfg.write_text(STATION.format(ep=ep, maestro="linecalsim://footprint/maestro", slots=slots))
    ports_file = tmp / "ports.json"
    sim = subprocess.Popen([sys.executable, "-m", "linecal", "sim", "serve", "--config", str(sim_cfg),
                            "--ports-out", str(ports_file)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    while not ports_file.exists():
        time.sleep(0.05)  # waiting for the simulator process to publish its ptys
    ports = json.loads(ports_file.read_text())
    station_cfg = tmp / "station.toml"
    slots = "".join(SLOT.format(i=i, port=ports[f"imu{i}"], kind="line" if i % 2 == 0 else "framed") for i in range(4))
    station_cfg.write_text(STATION.format(ep=ep, maestro=ports["maestro"], slots=slots).split("[simulator]")[0])
    idle = subprocess.Popen([sys.executable, "-c", "import numpy, pydantic, zenoh, serial, stations.agent, "
                             "stations.runner; import time; time.sleep(3600)"])
    station = subprocess.Popen([sys.executable, "-m", "linecal", "station", "--config", str(station_cfg),
                                "--serial", "0=A", "--serial", "1=B", "--serial", "2=C", "--serial", "3=D"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    time.sleep(5.0)  # start-up: imports, bus, first poses
    results: dict[str, tuple[float, float]] = {}

    def run(name: str, pid: int) -> None:
        results[name] = measure(pid, args.seconds)

    threads = [threading.Thread(target=run, args=(n, p.pid)) for n, p in
               (("station", station), ("idle", idle), ("simulator", sim))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for p in (station, idle, sim):
        p.terminate()
        p.wait(timeout=20)
    token.undeclare()
    router.close()
    s_cpu, s_rss = results["station"]
    i_cpu, i_rss = results["idle"]
    print(f"station agent, 4 IMU slots at 256 Hz, {args.seconds:.0f} s of the report's routine in real time")
    print(f"  {'process':<34}{'CPU share':>10}{'peak RSS MiB':>14}")
    print(f"  {'station agent':<34}{s_cpu:>9.1%}{s_rss:>14.0f}")
    print(f"  {'baseline: idle, same imports':<34}{i_cpu:>9.1%}{i_rss:>14.0f}")
    print(f"  {'simulator (not on a station PC)':<34}{results['simulator'][0]:>9.1%}{results['simulator'][1]:>14.0f}")
    print(f"  station / baseline memory: {s_rss / i_rss:.2f}x; streaming adds {s_rss - i_rss:.0f} MiB "
          f"and {s_cpu - i_cpu:.1%} of one core")


if __name__ == "__main__":
    main()
