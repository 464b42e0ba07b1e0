"""A batch started from the console on the multi-process line (router, solver, results, two simulated stations
and the console, each its own process) is filed, and the console shows it: each station's run through its
phases in order, then each unit's verdict. How soon after the record is stored is measured by
``bench/console_latency.py``, not asserted here (a loaded machine is slower, never wrong)."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import free_port
from tests.deploy.procs import Proc, copy_deploy, sim_station, start_line_server

STATIONS = ("sim-01", "sim-02")
#: The phases a station's card goes through for one batch, in this order (one may pass between two snapshots).
PHASES = ("starting", "running", "fitting", "filing", "done")
PASSWORD = "runs-the-batches-7"


def _console_file(d: Path, tmp: Path, router_port: int, port: int) -> Path:
    path = d / "console-local.toml"
    path.write_text(f'line = "line-a"\nhost = "127.0.0.1"\nport = {port}\nresults_dir = "{tmp}/state/results"\n'
                    f'stations = {list(STATIONS)!r}\n'.replace("'", '"')
                    + f'[bus]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{router_port}"]\n')
    return path


def _card(snap: dict[str, Any], sid: str) -> dict[str, Any]:
    return next((c for c in snap["stations"] if c["station"] == sid), {})


def _follow(base: str, cookies: httpx.Cookies, out: queue.Queue[dict[str, Any]]) -> None:
    """The console's event stream as a page gets it: each snapshot, in order."""
    with httpx.Client(base_url=base, cookies=cookies, timeout=httpx.Timeout(30, read=None)) as http, \
            http.stream("GET", "/api/events") as stream, suppress(httpx.HTTPError):  # ends as the console stops
        for line in stream.iter_lines():
            if line.startswith("data: "):
                out.put(json.loads(line[6:]))


@pytest.mark.slow
def test_a_batch_started_from_the_console_is_filed_and_shown(tmp_path: Path) -> None:
    router_port = free_port()
    d = copy_deploy(tmp_path, router_port)
    procs: list[Proc] = []
    try:
        _, results, _ = start_line_server(d, procs)
        for n, seed in zip(STATIONS, (11, 12), strict=True):
            st = Proc("station", "--config", str(sim_station(d, n, seed)), "--commands", "--runs", "1", name=n)
            procs.append(st)
            st.wait_for(rf"station {n} ready")
        port = free_port()
        config = _console_file(d, tmp_path, router_port, port)
        added = subprocess.run([sys.executable, "-m", "linecal", "console", "user", "add", "olga", "--role",
                                "operator", "--config", str(config), "--password-stdin"], input=f"{PASSWORD}\n",
                               text=True, capture_output=True, timeout=120)
        assert added.returncode == 0, added.stderr
        console = Proc("console", "--config", str(config), name="console")
        procs.append(console)
        console.wait_for("console of line line-a on")
        base = f"http://127.0.0.1:{port}"
        snaps: queue.Queue[dict[str, Any]] = queue.Queue()
        with httpx.Client(base_url=base, timeout=30) as http:
            assert http.post("/login", data={"user": "olga", "password": PASSWORD}).status_code == 303
            threading.Thread(target=_follow, args=(base, http.cookies, snaps), daemon=True).start()  # ends with it
            serials = {n: {"0": f"MP-{n}-0", "1": f"MP-{n}-1"} for n in STATIONS}
            for n in STATIONS:
                # the console may hear of a station a moment after it is on the bus: ask until it answers
                deadline = time.monotonic() + 60
                while True:
                    r = http.post(f"/api/station/{n}/command", headers={"X-Linecal-Console": "1"},
                                  json={"command": "start", "serials": serials[n]})
                    reply = r.json()
                    if reply.get("accepted") or time.monotonic() > deadline:
                        break
                assert reply["accepted"], reply
            for n in STATIONS:  # every record of the batch is stored, by the results service's own log
                for slot in ("0", "1"):
                    results.wait_for(rf"stored {serials[n][slot]} ", timeout_s=240)
            done: dict[str, dict[str, Any]] = {}
            seen: dict[str, list[str]] = {n: [] for n in STATIONS}
            while len(done) < len(STATIONS):
                snap = snaps.get(timeout=60)
                for n in STATIONS:
                    status = _card(snap, n).get("run_status")
                    if n not in done and status in PHASES and (not seen[n] or seen[n][-1] != status):
                        seen[n].append(status)
                    if n not in done and status == "done":
                        done[n] = _card(snap, n)
            for n in STATIONS:
                card = done[n]
                # the phases shown are the batch's, in order, ending with it filed
                assert seen[n] == sorted(set(seen[n]), key=PHASES.index) and seen[n][-1] == "done", seen[n]
                slots = {str(s["slot"]): s for s in card["slots"]}
                for slot in ("0", "1"):
                    assert slots[slot]["serial"] == serials[n][slot]
                    assert slots[slot]["verdict"] == "PASS", slots[slot]
            rows = http.get("/api/results", params={"serial": "MP-"}).json()
            assert sorted(r["unit_serial"] for r in rows["rows"]) == sorted(
                s for n in STATIONS for s in serials[n].values())
        # who did it: the account added, its login and each start, in the trail beside the results index
        trail = subprocess.run([sys.executable, "-m", "linecal", "audit", "--config", str(config), "--user", "olga"],
                               text=True, capture_output=True, timeout=60)
        assert trail.returncode == 0, trail.stderr
        actions = [line.split("\t")[5:8] for line in trail.stdout.splitlines()[1:]]
        assert ["login", "", "ok"] in actions
        assert [a[0] for a in actions if a[0] == "start" and a[2] == "ok"] == ["start", "start"]
        verified = subprocess.run([sys.executable, "-m", "linecal", "audit", "verify", "--config", str(config)],
                                  text=True, capture_output=True, timeout=60)
        assert verified.returncode == 0 and "the chain holds" in verified.stdout, verified.stdout
        for n in STATIONS:  # and the station logged the sender of its batch
            next(p for p in procs if p.name == n).wait_for(r"command start from olga accepted")
    finally:
        for p in reversed(procs):
            p.stop()
