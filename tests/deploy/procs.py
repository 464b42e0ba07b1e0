"""Start linecal commands as separate OS processes from the shipped deploy/ files (ports rewritten)."""

from __future__ import annotations

import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

DEPLOY = Path(__file__).parents[2] / "deploy"
PRODUCTS = Path(__file__).parents[2] / "shared" / "products"


def copy_deploy(tmp: Path, port: int) -> Path:
    """The deploy files in ``tmp``, every 7447 replaced by ``port``, the metrics ports by 0 (any free one), state
    paths moved into ``tmp``."""
    out = tmp / "deploy"
    shutil.copytree(DEPLOY, out)
    for f in out.glob("*"):
        if f.suffix in (".toml", ".json5"):
            text = f.read_text().replace("7447", str(port)).replace("tcp/linecal-server:", "tcp/127.0.0.1:")
            text = text.replace("/var/lib/linecal/", f"{tmp}/state/")
            text = text.replace('"../shared/products/', f'"{PRODUCTS}/')  # the copy is not beside shared/
            # the metrics ports: any free one (two solvers of a test, or another test beside it, share none)
            text = re.sub(r"^port = 947[1-3]$", "port = 0", text, flags=re.MULTILINE)
            f.write_text(text)
    return out


def relocated(text: str) -> str:
    """A shipped station file's text made to work from another folder: its routine and product by path."""
    text = text.replace('routine_file = "routine.toml"', f'routine_file = "{DEPLOY / "routine.toml"}"')
    return text.replace('"../shared/products/', f'"{PRODUCTS}/')


def sim_station(deploy: Path, name: str, seed: int) -> Path:
    text = (deploy / "station-sim.toml").read_text().replace("sim-01", name)
    text = re.sub(r"seed = \d+", f"seed = {seed}", text)
    path = deploy / f"station-{name}.toml"
    path.write_text(text)
    return path


class Proc:
    """A child process whose output lines are collected on a queue (and kept for failure messages)."""

    def __init__(self, *args: str, name: str) -> None:
        self.name = name
        self.args = args
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self.p = subprocess.Popen([sys.executable, "-m", "linecal", *args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip())
            self._q.put(line)

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> str:
        rx = re.compile(pattern)
        for line in self.lines:
            if rx.search(line):
                return line
        while True:
            try:
                line = self._q.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"{self.name}: no line matching {pattern!r} within {timeout_s} s:\n"
                                     + "\n".join(self.lines[-30:])) from None
            if rx.search(line):
                return line

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout=60)  # a busy machine: a service drawing plots may take a while
        except subprocess.TimeoutExpired:
            self.p.kill()
            return self.p.wait()

    def kill9(self) -> int:
        """``kill -9``: no clean-up of any kind, as a crash or a power cut of the process."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGKILL)
        return self.p.wait(timeout=20)

    def again(self, name: str | None = None) -> Proc:
        """The same command started afresh (as a service manager restarts it)."""
        return Proc(*self.args, name=name or f"{self.name} again")

    def exit_code(self, timeout_s: float) -> int:
        """Wait for the process to end by itself; its last lines in the message if it does not."""
        try:
            return self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still runs after {timeout_s} s:\n"
                                 + "\n".join(self.lines[-30:])) from None


def start_line_server(d: Path, procs: list[Proc]) -> tuple[Proc, Proc, Proc]:
    """Router, then results and solver, from the deploy files; each waited for until ready."""
    router = Proc("router", "--config", str(d / "router.json5"), name="router")
    procs.append(router)
    router.wait_for("router ready")
    results = Proc("results", "--config", str(d / "results.toml"), name="results")
    solver = Proc("solver", "--config", str(d / "solver.toml"), name="solver")
    procs += [results, solver]
    results.wait_for("results service ready")
    solver.wait_for("solver solver-1 ready")
    return router, results, solver
