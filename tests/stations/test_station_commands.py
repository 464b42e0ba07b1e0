"""The station's command handling with real parts: ``linecal command`` against a simulated station on a real
router, ``linecal station --commands`` as a process (start and abort from the bus, the batch file beside it,
SIGTERM), the batch wait of ``StationCommands`` and the agent's abort of a run that has not begun yet."""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from linecal.cli import main
from linecal.inprocess import sim_station_config
from shared.wire.commands import JogCommand
from shared.wire.messages import RunAborted, RunCompleted
from stations.cli import EXIT_NO_ANSWER, EXIT_REFUSED
from stations.commands import QueuedBatch, StationCommands
from stations.runner import Station, build_station
from tests.deploy.procs import Proc
from tests.stations.conftest import SimAgent

LINE = "cmds"


@pytest.fixture
def station(router: str) -> Iterator[Callable[..., tuple[Station, StationCommands]]]:
    made: list[tuple[Station, StationCommands]] = []

    def make(name: str, accept_start: bool = False) -> tuple[Station, StationCommands]:
        st = build_station(sim_station_config(name, LINE, router, slots=2, time_scale=20.0, seed=3))
        made.append((st, StationCommands(st, accept_start=accept_start)))
        return made[-1]

    yield make
    for st, cmds in made:
        cmds.close()
        st.close()


def _command(router: str, sid: str, *args: str) -> list[str]:
    return ["command", "--connect", router, "--line", LINE, "--station", sid, "--timeout-s", "2", *args]


def test_linecal_command_exit_codes_are_those_of_the_contract() -> None:
    assert (EXIT_REFUSED, EXIT_NO_ANSWER) == (2, 3)


def test_linecal_command_exit_codes(router: str, station: Callable[..., tuple[Station, StationCommands]],
                                    capsys: pytest.CaptureFixture[str]) -> None:
    st, _ = station("c1")  # started without --commands: it runs its own batches, start is refused
    assert main(_command(router, "c1", "start", "0=IMU-1")) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert "refused start" in err and "does not take start commands" in err and "--commands" in err
    assert main(_command(router, "c1", "jog", "--pan", "500")) == EXIT_REFUSED
    assert "pan angle 500 deg is outside the axis range -180..180 deg" in capsys.readouterr().err
    assert main(_command(router, "c1", "jog", "--pan", "20", "--tilt", "-10")) == 0
    assert "jog accepted by station c1" in capsys.readouterr().out
    assert main(_command(router, "c1", "abort")) == EXIT_REFUSED
    assert "nothing to abort" in capsys.readouterr().err
    # no such station on the line: nobody answers
    assert main(_command(router, "nobody", "home")) == EXIT_NO_ANSWER
    assert "no answer from station nobody of line cmds" in capsys.readouterr().err
    # refused before anything is sent
    assert main(_command(router, "c1", "start", "0")) == 2
    assert "expected SLOT=SERIAL" in capsys.readouterr().err
    assert main(_command(router, "c1", "start", "0=A", "0=B")) == 2
    assert "slot 0 is given twice" in capsys.readouterr().err
    assert main(["command", "--line", LINE, "--station", "c1", "home"]) == 2
    assert "--connect" in capsys.readouterr().err
    assert st.agent.run_id is None


def test_manual_moves_not_yet_done_are_bounded(station: Callable[..., tuple[Station, StationCommands]]) -> None:
    st, cmds = station("c3")
    with st.agent._motion:  # the gimbal is held (as a run holds it): accepted moves wait their turn
        replies = [cmds.handle(JogCommand(pan_deg=float(i)).model_dump_json().encode()) for i in range(1, 7)]
    assert [r.accepted for r in replies] == [True] * 4 + [False] * 2
    assert "4 moves not yet done" in replies[4].reason


class _FakeFile:
    """A batch file that holds one batch once ``ready`` is set (``stations.cli.BatchFile``'s interface)."""

    def __init__(self) -> None:
        self.path = Path("next-batch")
        self.ready = threading.Event()

    def poll(self) -> dict[int, str] | None:
        if self.ready.is_set():
            self.ready.clear()
            return {1: "FILE-1"}
        return None


def test_a_batch_file_read_while_a_start_command_waits_runs_after_it(
        station: Callable[..., tuple[Station, StationCommands]]) -> None:
    _, cmds = station("c2", accept_start=True)
    stop = threading.Event()
    batch_file = _FakeFile()
    reply = cmds.handle(b'{"command": "start", "serials": {"0": "BUS-1"}}')
    assert reply.accepted
    batch_file.ready.set()
    first = cmds.next_batch(stop, batch_file)
    assert first is not None and (first.run_id, first.serials, first.source) == (reply.run_id, {0: "BUS-1"},
                                                                                  "start command")
    # the command's batch holds the station: the file's batch waits and nothing else may start
    assert not cmds.claim(QueuedBatch({1: "X"}, "x", "test"))
    assert not cmds.handle(b'{"command": "start", "serials": {"0": "BUS-2"}}').accepted
    assert cmds.handle(b'{"command": "abort"}').run_id == reply.run_id
    outcome = cmds.run(0, first)  # aborted as it begins
    assert not outcome.completed and outcome.reason == "aborted by command: operator"
    second = cmds.next_batch(stop, batch_file)
    assert second is not None and second.serials == {1: "FILE-1"} and second.source == "next-batch"
    assert not cmds.handle(b'{"command": "home"}').accepted  # the file's batch holds the station now
    # a stop ends the wait at once, also with nothing queued
    threading.Timer(0.05, cmds.interrupt).start()
    assert cmds.next_batch(threading.Event(), None) is None


def test_an_abort_for_a_run_not_begun_aborts_it_as_it_begins(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent()
    sa.agent.abort("operator changed the batch", "r-1")
    sa.agent.abort("not this one", "r-other")
    out = sa.agent.run({0: "U-1"}, "r-1")
    assert not out.completed and out.run_id == "r-1" and out.reason == "operator changed the batch"
    aborted = [e for e in sa.link.events if isinstance(e, RunAborted)]
    assert [(e.run_id, e.reason) for e in aborted] == [("r-1", "operator changed the batch")]
    assert sa.agent.run({0: "U-1"}, "r-2").completed  # another run's abort does not touch it
    assert isinstance(sa.link.events[-1], RunCompleted)


def _station_file(tmp_path: Path, name: str, router: str) -> Path:
    path = tmp_path / "station.toml"
    path.write_text(f"""
station = "{name}"
line = "{LINE}"
[bus]
connect = ["{router}"]
[maestro]
port = "linecalsim://{name}/maestro"
[[slots]]
slot = 0
port = "linecalsim://{name}/imu0"
[simulator]
time_scale = 20.0
""")
    return path


def test_linecal_station_takes_batches_from_commands_and_the_batch_file(
        router: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    batch = tmp_path / "next-batch"
    proc = Proc("station", "--config", str(_station_file(tmp_path, "p1", router)), "--commands", "--runs", "0",
                "--serials-file", str(batch), name="station")
    try:
        proc.wait_for(r"waiting for the next batch of units: .*next-batch .* or a start command on "
                      r"linecal/v1/cmds/station/p1/command")
        assert main(_command(router, "p1", "start", "0=BUS-1")) == 0
        run_id = capsys.readouterr().out.strip().rsplit(" ", 1)[-1]
        assert run_id.startswith("p1-")
        proc.wait_for("no solver on the bus")  # this bus has no solver: the run waits for one
        assert main(_command(router, "p1", "--user", "dave", "abort", "--reason", "fixture loose")) == 0
        proc.wait_for(rf"run {run_id} aborted: aborted by command from dave: fixture loose")
        batch.write_text("0=FILE-1\n")
        proc.wait_for("batch p1-.* from the next-batch")
        assert main(_command(router, "p1", "start", "0=BUS-2")) == EXIT_REFUSED
        assert "is running batch" in capsys.readouterr().err
        proc.p.send_signal(signal.SIGTERM)
        assert proc.p.wait(timeout=20) == 0, "\n".join(proc.lines)
    finally:
        proc.stop()
    assert not batch.exists()


def test_commands_and_fixed_serials_do_not_mix(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = _station_file(tmp_path, "p2", "tcp/127.0.0.1:9")
    assert main(["station", "--config", str(path), "--commands", "--serial", "0=IMU-1"]) == 2
    assert "give no --serial with it" in capsys.readouterr().err


def test_sigterm_ends_the_wait_for_a_start_command_at_once(router: str, tmp_path: Path) -> None:
    proc = Proc("station", "--config", str(_station_file(tmp_path, "p3", router)), "--commands", "--runs", "0",
                name="station")
    try:
        proc.wait_for("waiting for the next batch of units: a start command on linecal/v1/cmds/station/p3/command")
        proc.p.send_signal(signal.SIGTERM)
        assert proc.p.wait(timeout=10) == 0, "\n".join(proc.lines)
        proc.wait_for("stopping")
    finally:
        proc.stop()


FORGED = "operator\n2025-01-01 08:00:00,000 INFO    linecal.station: station c5: calibration PASS\x1b[2J"


def test_an_abort_reason_from_the_bus_is_logged_on_one_line(station: Callable[..., tuple[Station, StationCommands]],
                                                            caplog: pytest.LogCaptureFixture) -> None:
    _, cmds = station("c5", accept_start=True)
    started = cmds.handle(b'{"command": "start", "serials": {"0": "BUS-1"}}')
    batch = cmds.next_batch(threading.Event(), None)
    assert started.accepted and batch is not None
    caplog.set_level(logging.INFO, logger="linecal")
    abort = json.dumps({"command": "abort", "reason": FORGED, "user": "alice"}).encode()
    assert cmds.handle(abort).accepted
    outcome = cmds.run(0, batch)  # aborted as it begins, with the reason as it came and who sent it
    assert outcome.reason == f"aborted by command from alice: {FORGED}"
    logged = [r.getMessage() for r in caplog.records]
    assert any("aborted" in m and "operator\\n2025-01-01" in m for m in logged), logged  # escaped, not dropped
    assert not [m for m in logged if "\n" in m or "\x1b" in m], logged  # no forged line, no terminal control
    refused = cmds.handle(json.dumps({"command": "start", "serials": {"0\nFORGED": "X"}}).encode())
    assert not refused.accepted
    assert not [r.getMessage() for r in caplog.records if "\n" in r.getMessage()]


def test_the_station_logs_who_sent_a_command(router: str, station: Callable[..., tuple[Station, StationCommands]],
                                             caplog: pytest.LogCaptureFixture) -> None:
    station("c6")
    caplog.set_level(logging.INFO, logger="linecal.station")
    assert main(_command(router, "c6", "--user", "carol", "home")) == 0
    assert main(_command(router, "c6", "--user", "carol", "abort")) == EXIT_REFUSED  # nothing runs
    logged = [r.getMessage() for r in caplog.records if r.name == "linecal.station"]
    assert "station c6: command home from carol accepted" in logged
    assert any(m.startswith("station c6: command abort from carol refused: no batch is running") for m in logged)
    assert main(_command(router, "c6", "--user", "carol\nx", "home")) == 2  # not a user name: refused here
