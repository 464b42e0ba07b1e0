"""The line as separate OS processes, started from the very files in deploy/."""

from __future__ import annotations

import json
import re
import signal
import urllib.request
from pathlib import Path

import numpy as np

from shared.records import SensorCalibration, Verdict, load_record
from tests.conftest import free_port
from tests.deploy.procs import Proc, copy_deploy, sim_station, start_line_server


def _check_against_truth(results: Path, truth_file: Path, station: str) -> None:
    truth = json.loads(truth_file.read_text())["units"]
    recs = [load_record(p.read_text()) for p in results.glob("*/*/calibration.json")]
    mine = [r for r in recs if r.station == station]
    assert len(mine) == 2
    for rec in mine:
        assert rec.verdict is Verdict.PASS
        for kind in ("accel", "gyro", "mag"):
            cal = getattr(rec, kind)
            assert isinstance(cal, SensorCalibration)
            true_gain = np.diag(np.array(truth[str(rec.slot)][kind]["gain"]))
            # eq. 7 with the angle the gimbal really turned (its servos turn 180 +- up to 0.38 deg)
            rtol = 1e-3 if kind == "gyro" else 2e-3
            np.testing.assert_allclose(np.array(cal.gain_diagonal(), dtype=float), true_gain, rtol=rtol)


def test_router_services_and_two_stations_as_processes(tmp_path: Path) -> None:
    d = copy_deploy(tmp_path, free_port())
    procs: list[Proc] = []
    try:
        _, results, solver = start_line_server(d, procs)
        stations = [Proc("station", "--config", str(sim_station(d, n, seed)), "--runs", "1", name=n)
                    for n, seed in (("sim-01", 1), ("sim-02", 2))]
        procs += stations
        for st in stations:
            st.wait_for(r"station sim-0\d ready")
        for st in stations:
            assert st.p.wait(timeout=180) == 0, "\n".join(st.lines[-20:])
            # a station exits only once the solver reported its run fitted, and says what became of its units
            assert st.wait_for(r"run \S+ fitted: SIM-sim-0\d-000-0 PASS, SIM-sim-0\d-000-1 PASS")
        out = tmp_path / "state" / "results"
        for name in ("sim-01", "sim-02"):
            for slot in (0, 1):
                try:
                    results.wait_for(rf"stored SIM-{name}-000-{slot} ")
                except AssertionError as exc:  # say what the solver made of the run
                    raise AssertionError(f"{exc}\nsolver:\n" + "\n".join(solver.lines[-30:])) from None
        for name in ("sim-01", "sim-02"):
            _check_against_truth(out, d / f"{name}-truth.json", name)
        status = Proc("solver", "--config", str(d / "solver.toml"), "--status", name="status")
        assert status.p.wait(timeout=30) == 0, status.lines
        counters = json.loads("\n".join(status.lines[status.lines.index("{"):]))
        assert counters["runs_fitted"] == 2 and counters["units_fitted"] == 4
        assert counters["deliveries"]["acked"] == 4 and counters["rejected_messages"] == {}
        # the shipped files' metrics and health endpoints, scraped as the plant's Prometheus does
        for proc, sample in ((solver, "linecal_solver_fit_latency_seconds_count 2.0"),
                             (results, 'linecal_results_units_filed_total{verdict="PASS"} 4.0')):
            url = re.search(r"serves /metrics, /healthz and /readyz on (http://127\.0\.0\.1:\d+/)",
                            proc.wait_for("serves /metrics")).group(1)  # type: ignore[union-attr]
            with urllib.request.urlopen(url + "readyz", timeout=30) as r:
                assert r.status == 200 and r.read() == b"ready\n"
            with urllib.request.urlopen(url + "metrics", timeout=30) as r:
                assert sample in r.read().decode().splitlines()
    finally:
        codes = {p.name: p.stop() for p in reversed(procs)}
    assert all(code == 0 for name, code in codes.items() if not name.startswith("sim")), codes


def test_a_station_started_before_the_router_completes_once_it_starts(tmp_path: Path) -> None:
    d = copy_deploy(tmp_path, free_port())
    procs: list[Proc] = []
    try:
        station = Proc("station", "--config", str(sim_station(d, "early", 3)), "--runs", "1", name="early")
        procs.append(station)
        station.wait_for("connecting to the bus")
        assert station.p.poll() is None  # waiting, not failed
        router = Proc("router", "--config", str(d / "router.json5"), name="router")
        solver = Proc("solver", "--config", str(d / "solver.toml"), name="solver")
        results = Proc("results", "--config", str(d / "results.toml"), name="results")
        procs += [router, solver, results]
        station.wait_for("station early ready")
        assert station.p.wait(timeout=120) == 0, "\n".join(station.lines[-20:])
        for slot in (0, 1):
            results.wait_for(rf"stored SIM-early-000-{slot} ")
        out = tmp_path / "state" / "results"
        assert len(list(out.glob("*/*/calibration.json"))) == 2
    finally:
        for p in reversed(procs):
            p.stop()


def test_services_carry_on_when_the_router_restarts(tmp_path: Path) -> None:
    d = copy_deploy(tmp_path, free_port())
    procs: list[Proc] = []
    try:
        router, results, solver = start_line_server(d, procs)
        assert router.stop() == 0
        solver.wait_for("solver lost the bus")
        results.wait_for("results service lost the bus")
        router = Proc("router", "--config", str(d / "router.json5"), name="router again")
        procs.append(router)
        solver.wait_for("solver is on the bus")
        results.wait_for("results service is on the bus")
        station = Proc("station", "--config", str(sim_station(d, "after", 4)), "--runs", "1", name="after")
        procs.append(station)
        assert station.p.wait(timeout=120) == 0, "\n".join(station.lines[-20:])
        for slot in (0, 1):
            results.wait_for(rf"stored SIM-after-000-{slot} ")
    finally:
        for p in reversed(procs):
            p.stop()


def test_services_waiting_for_a_router_that_is_down_stop_on_sigterm(tmp_path: Path) -> None:
    """A service waits for its router for ever (it may start first), in Zenoh's native open: a stop then (a
    service manager's, Ctrl-C) still ends it at once, cleanly."""
    d = copy_deploy(tmp_path, free_port())  # nothing listens there
    procs = [Proc(kind, "--config", str(d / f"{kind}.toml"), name=kind) for kind in ("solver", "results")]
    try:
        for p in procs:
            p.wait_for("connecting to the bus")
            assert p.p.poll() is None  # waiting, not failed
        for p in procs:
            p.p.send_signal(signal.SIGTERM)
        for p in procs:
            assert p.exit_code(timeout_s=30) == 0, "\n".join(p.lines[-20:])
            assert p.wait_for("stopped before it reached the bus", timeout_s=5)
    finally:
        for p in procs:
            p.stop()

