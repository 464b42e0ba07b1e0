"""``linecal station`` and ``linecal gimbal`` as an operator uses them: serials checked where they are typed,
serials files that may be wrong, stopping while waiting for a batch, one-line errors."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from linecal.cli import main
from tests.deploy.procs import DEPLOY, Proc, relocated


def test_a_bad_serial_is_refused_before_anything_connects(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "linecal", "station", "--config", str(DEPLOY / "station-sim.toml"),
                          "--serial", "0=../../x"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "'../../x'" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert "connecting" not in run.stdout and list(tmp_path.iterdir()) == []


def _station_file(tmp_path: Path, router: str) -> Path:
    text = relocated((DEPLOY / "station-sim.toml").read_text().replace("tcp/127.0.0.1:7447", router))
    path = tmp_path / "station.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 0), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_bad_batch_files_are_kept_and_a_signal_ends_the_wait(tmp_path: Path, router: str, sig: signal.Signals,
                                                             code: int) -> None:
    batch = tmp_path / "next-batch"
    station = Proc("station", "--config", str(_station_file(tmp_path, router)), "--runs", "0",
                   "--serials-file", str(batch), "--state-dir", str(tmp_path / "state"), name="station")
    try:
        station.wait_for("waiting for the next batch")
        batch.write_text("0=IMU-0042\n1=IMU 0043\n")
        station.wait_for(r"next-batch rejected.*'IMU 0043'")
        assert not batch.exists() and (tmp_path / "next-batch.rejected").read_text() == "0=IMU-0042\n1=IMU 0043\n"
        batch.write_text("0=IMU-0042\n0=IMU-0043\n")
        station.wait_for(r"next-batch rejected.*slot 0 is given twice")
        assert station.p.poll() is None  # still waiting for a good file
        station.p.send_signal(sig)
        assert station.p.wait(timeout=10) == code, "\n".join(station.lines)
        station.wait_for("stopping")
    finally:
        station.stop()
    assert (tmp_path / "state" / "sim-01-truth.json").exists()  # --state-dir holds what the station writes
    assert (tmp_path / "state" / "station-retention" / "sim-01").is_dir()  # its retained runs' folder too


def test_configuration_errors_are_one_line_naming_file_and_field(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "station.toml"
    bad.write_text('station = "g1"\nbogus = 1\n[maestro]\ntimeout_s = -1\n[[slots]]\nslot = 0\n')
    assert main(["station", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(bad) in err and "http" not in err
    assert "bogus" in err and "maestro.timeout_s" in err and "slots[0].port" in err


def test_gimbal_commands_work_on_a_simulated_station_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["gimbal", "move", "--config", str(DEPLOY / "station-sim.toml"), "--pan", "90"]) == 0
    out = capsys.readouterr().out
    assert "pan 6480" in out and "pan 90.00 deg" in out
    assert main(["gimbal", "status", "--config", str(DEPLOY / "station-sim.toml")]) == 0
    assert "errors: none" in capsys.readouterr().out


def test_a_serials_file_in_a_missing_folder_is_refused_at_once(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    args = ["station", "--config", str(DEPLOY / "station-sim.toml"), "--serials-file", str(tmp_path / "no" / "nb")]
    assert main(args) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_command_to_a_router_that_is_away_is_no_answer(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["command", "--connect", "tcp/127.0.0.1:1", "--line", "l", "--station", "g1", "home"]) == 3
    err = capsys.readouterr().err.strip()
    assert err == "linecal command: cannot reach the router at tcp/127.0.0.1:1: is it running?"
    assert ".rs" not in err


def _grid_routine(tmp_path: Path) -> Path:
    f = tmp_path / "wide.toml"
    # tilt -120 is outside -90..90 at 9 roll angles of step 0 and at 9 more of step 1
    f.write_text("""
name = "wide"
[[steps]]
kind = "grid"
roll_deg = {start = -180, stop = 180, step = 45}
tilt_deg = [-120, 0, 90]
dwell_s = 0.5
[[steps]]
kind = "grid"
roll_deg = {start = -180, stop = 180, step = 45}
tilt_deg = [-120, 45]
dwell_s = 0.5
[[steps]]
kind = "rotation"
axis = "y"
gimbal_axis = "tilt"
start_deg = -90
end_deg = 90
""")
    return f


def test_routine_check_groups_a_problem_says_it_first_and_exits_2(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["routine", "check", str(_grid_routine(tmp_path))]) == 2
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    tilt = [line for line in lines if "tilt angle -120 deg is outside" in line]
    assert len(tilt) == 1 and lines[0] == tilt[0]  # said once, before the figures
    assert tilt[0].endswith("(at 18 poses: step 0 (grid) 9, step 1 (grid) 9)")
    assert "cannot run on this gimbal" in captured.err and "\n" not in captured.err.strip()
    with pytest.raises(SystemExit):
        main(["routine", "check", "--help"])
    assert "2 it cannot" in " ".join(capsys.readouterr().out.split())


def test_group_problems_keeps_different_problems_apart() -> None:
    from linecal.routine_check import group_problems

    assert group_problems(["step 0 (grid): A", "step 0 (grid): A", "step 2: B", "coverage"]) == [
        "A (at 2 poses: step 0 (grid))", "step 2: B", "coverage"]


def _sim_serve(cwd: Path, config: Path, *extra: str) -> None:
    """``linecal sim serve`` run in ``cwd`` until its ptys are up, then stopped."""
    import queue
    import threading

    p = subprocess.Popen([sys.executable, "-m", "linecal", "sim", "serve", "--config", str(config), *extra],
                         cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).parents[2])})
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    try:
        seen: list[str] = []
        while not any("ready on" in s for s in seen):
            seen.append(lines.get(timeout=60))
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=20)


def test_sim_serve_never_writes_beside_the_station_file(tmp_path: Path) -> None:
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    config = shipped / "station-sim.toml"
    config.write_text(relocated((DEPLOY / "station-sim.toml").read_text()))
    here = tmp_path / "here"
    here.mkdir()
    _sim_serve(here, config)
    assert (here / "sim-01-truth.json").exists() and list(shipped.iterdir()) == [config]
    _sim_serve(here, config, "--state-dir", str(tmp_path / "state"))
    assert (tmp_path / "state" / "sim-01-truth.json").exists() and list(shipped.iterdir()) == [config]
