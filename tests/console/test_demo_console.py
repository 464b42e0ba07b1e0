"""``linecal demo --console`` as a process: it prints the console's URL, a one-time account, and the router's
endpoint with a ``linecal command`` line that works, and the services' ready metrics endpoints (``--metrics``);
serves the line page's data once logged in, and stops cleanly on Ctrl-C."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]


def test_demo_console_serves_until_interrupted(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "linecal", "demo", "--console", "--stations", "1", "--slots", "1", "--no-plots",
         "--metrics", "--out", str(tmp_path / "out")], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    try:
        url = ""
        while not url:
            line = lines.get(timeout=120)
            if line.startswith("console: "):
                url = line.split()[1]
        assert url.startswith("http://127.0.0.1:")
        account = lines.get(timeout=30).split()
        assert account[:3] == ["log", "in", "as:"] and account[3] == "demo"  # a one-time account of this run
        password = account[4]
        router, example = lines.get(timeout=30), lines.get(timeout=30)
        assert router.startswith("router: tcp/127.0.0.1:")
        # --metrics: each service's endpoint on loopback, ready
        metrics = [lines.get(timeout=30).split() for _ in range(3)]
        assert [m[3] for m in metrics] == ["solver:", "results", "console:"], metrics
        for m in metrics:
            scrape = next(word for word in m if word.startswith("http://127.0.0.1:"))
            assert httpx.get(scrape.removesuffix("metrics") + "readyz", timeout=30).text == "ready\n"
        # the example command line works against the demo: the station answers and accepts Go Home
        argv = example.split()
        assert argv[:2] == ["linecal", "command"] and argv[argv.index("--connect") + 1] == router.split()[1]
        done = subprocess.run([sys.executable, "-m", "linecal", *argv[1:]], cwd=tmp_path, env=env, text=True,
                              capture_output=True, timeout=120)
        assert done.returncode == 0, done.stderr
        with httpx.Client(base_url=url, timeout=30) as http:
            assert http.get("api/line").status_code == 401  # nothing without logging in
            assert http.post("login", data={"user": "demo", "password": "not-the-password"}).status_code == 401
            assert http.post("login", data={"user": "demo", "password": password}).status_code == 303
            snap = http.get("api/line").json()
            assert [s["station"] for s in snap["stations"]] == ["gimbal-01"]
            assert "linecal console" in http.get("").text and "demo (engineer)" in http.get("").text
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
