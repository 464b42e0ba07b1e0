"""Device supervision with real parts: an IMU port served on a pseudo-terminal that vanishes (EIO, then no
such file) and comes back; a station command that gives up with its own exit code; runs with empty slots."""

from __future__ import annotations

import queue
import re
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from shared.errors import DeviceError
from shared.wire.messages import GimbalState, RunAborted, RunCompleted, RunStarted
from stations.agent import RunOutcome, StationAgent
from stations.cli import EXIT_DEVICES_LOST
from stations.clock import Clock, ScaledClock
from stations.config import MaestroConfig, SlotConfig, StationConfig, SupervisionConfig
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.maestro.driver import MaestroDriver
from stations.runner import open_maestro, open_slot_imu
from stations.sim.pty_server import PtyServer
from stations.sim.world import SimConfig, SimWorld
from tests.deploy.procs import Proc
from tests.stations.conftest import RecordingLink, SimAgent, short_routine

#: Simulated seconds per real second. The devices stream on their own, as real ones do (a virtual clock
#: would stand still while the agent waits for a sample, and a pty drops what came before it was opened).
TIME_SCALE = 10.0


def _serve(world: SimWorld, device: str, link: Path) -> PtyServer:
    """Serve the simulated device on a new pty behind the fixed path ``link`` (as udev's by-id links)."""
    server = PtyServer(world.device(device))
    link.unlink(missing_ok=True)
    link.symlink_to(server.path)
    return server


def _state(states: queue.Queue[GimbalState], match: Callable[[GimbalState], bool]) -> GimbalState:
    while True:
        st = states.get(timeout=60)
        if match(st):
            return st


@pytest.fixture
def world_factory() -> Iterator[Callable[[str, StationConfig], SimWorld]]:
    made: list[SimWorld] = []

    def make(name: str, config: StationConfig, clock: Clock | None = None) -> SimWorld:
        assert config.simulator is not None
        adapters: dict[int, LineFormat | FrameFormat] = {s.slot: s.adapter for s in config.slots}
        made.append(SimWorld(name, config.simulator, config.gimbal, adapters, clock).register())
        return made[-1]

    yield make
    for w in made:
        w.unregister()


def test_an_imu_port_that_vanishes_mid_run_aborts_it_and_the_next_run_completes(
        tmp_path: Path, world_factory: Callable[..., SimWorld]) -> None:
    name, link = "sup1", tmp_path / "imu0"
    config = StationConfig(
        station=name, maestro=MaestroConfig(port=f"linecalsim://{name}/maestro", timeout_s=1.0),
        slots=[SlotConfig(slot=0, port=str(link)),
               SlotConfig(slot=1, port=f"linecalsim://{name}/imu1", adapter=FrameFormat())],
        supervision=SupervisionConfig(reopen_attempts=1000),  # it must not give up while the port is away
        simulator=SimConfig(time_scale=TIME_SCALE),
    )
    clock = ScaledClock(TIME_SCALE)
    world = world_factory(name, config, clock)
    servers = [_serve(world, "imu0", link)]
    pub = RecordingLink()
    agent = StationAgent(config, open_maestro(config), {s.slot: open_slot_imu(s) for s in config.slots},
                         pub, clock, short_routine(), reopen_imu=open_slot_imu,  # type: ignore[arg-type]
                         reopen_servos=open_maestro)
    real_move = agent.gimbal.move
    moves = 0

    def move_then_unplug(*args: object, **kwargs: object) -> object:
        nonlocal moves
        moves += 1
        if moves == 3:  # mid-run: the port goes away (EIO on the open one, then no such file)
            servers[0].close()
            link.unlink()
        return real_move(*args, **kwargs)  # type: ignore[arg-type]

    agent.gimbal.move = move_then_unplug  # type: ignore[method-assign,assignment]
    pool = ThreadPoolExecutor(1)
    try:
        first = agent.run({0: "IMU-A0", 1: "IMU-A1"})
        assert not first.completed and "IMU slot 0" in first.reason, first.reason
        assert isinstance(pub.events[-1], RunAborted) and "IMU slot 0" in pub.events[-1].reason
        assert not any(isinstance(e, RunCompleted) for e in pub.events)
        down = _state(pub.states, lambda s: s.health == "degraded")
        assert "IMU slot 0" in down.degraded_reason and down.phase == "degraded"
        assert agent.readers[0].error is not None and not agent.healthy

        agent.gimbal.move = real_move  # type: ignore[method-assign]
        servers.append(_serve(world, "imu0", link))  # plugged in again, on another pty behind the same path
        second = pool.submit(agent.run, {0: "IMU-B0", 1: "IMU-B1"})
        try:
            outcome: RunOutcome = second.result(timeout=120)
        finally:
            agent.shutdown("test over")  # ends the run if it still waits, so a failure here cannot hang
        assert outcome.completed, outcome.reason
        _state(pub.states, lambda s: s.health == "ok" and s.degraded_reason == "")
        started = [e for e in pub.events if isinstance(e, RunStarted)]
        done = [e for e in pub.events if isinstance(e, RunCompleted)]
        assert [e.run_id for e in done] == [outcome.run_id] == [started[-1].run_id]
        assert sorted(done[0].blocks) == [0, 1] and min(done[0].blocks.values()) > 0
        assert agent.lost.is_set() is False
    finally:
        pool.shutdown(wait=True)
        agent.close()
        for s in servers:
            s.close()


def test_a_station_whose_imu_stays_away_exits_with_its_own_code(tmp_path: Path, router: str,
                                                                 world_factory: Callable[..., SimWorld]) -> None:
    maestro, imu = tmp_path / "maestro", tmp_path / "imu0"
    station_file = tmp_path / "station.toml"
    station_file.write_text(f"""
station = "sup2"
line = "test"
[bus]
connect = ["{router}"]
[maestro]
port = "{maestro}"
[[slots]]
slot = 0
port = "{imu}"
[supervision]
reopen_attempts = 3
backoff_first_s = 0.05
backoff_max_s = 0.1
""")
    # the hardware, simulated in this process on real time and served on ptys as a real station sees it
    world = world_factory("sup2", StationConfig(station="sup2", slots=[SlotConfig(slot=0, port=str(imu))],
                                                simulator=SimConfig()))
    servers = [_serve(world, "maestro", maestro), _serve(world, "imu0", imu)]
    station = Proc("station", "--config", str(station_file), "--runs", "0", "--serials-file",
                   str(tmp_path / "next-batch"), name="station")
    try:
        station.wait_for("waiting for the next batch")
        servers[1].close()
        imu.unlink()
        assert station.p.wait(timeout=60) == EXIT_DEVICES_LOST, "\n".join(station.lines)
        station.wait_for("exiting with code 75")
    finally:
        station.stop()
        for s in servers:
            s.close()
    text = "\n".join(station.lines)
    # the backoff doubles from backoff_first_s up to backoff_max_s; it gives up after reopen_attempts
    assert re.findall(r"opening again in ([0-9.]+) s", text) == ["0.05", "0.1", "0.1"], text
    assert re.findall(r"reopen attempt (\d+) of 3 failed", text) == ["1", "2", "3"], text
    assert "gave up after 3 failed attempts" in text and "IMU slot 0" in text


def test_the_station_help_documents_the_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    from linecal.cli import main

    with pytest.raises(SystemExit):
        main(["station", "--help"])
    assert f"{EXIT_DEVICES_LOST} a device" in " ".join(capsys.readouterr().out.split())


def test_a_batch_with_slot_1_empty_runs_slot_0_only(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent()
    outcome = sa.agent.run({0: "IMU-0042"})
    assert outcome.completed, outcome.reason
    started = next(e for e in sa.link.events if isinstance(e, RunStarted))
    assert [(s.slot, s.unit_serial) for s in started.slots] == [(0, "IMU-0042")]
    segments = sa.link.segments()
    assert len(segments) == started.segments_expected
    assert all([r.slot for r in seg.ranges] == [0] for seg in segments)
    done = next(e for e in sa.link.events if isinstance(e, RunCompleted))
    assert list(done.blocks) == [0] and done.blocks[0] == len(sa.link.blocks[0])
    assert 1 not in sa.link.blocks  # the empty slot's reader streams on, unpublished
    assert sa.agent.readers[1].mark()[0] > 0
    # a slot the station does not have, or no unit at all, is refused
    for bad, says in (({5: "IMU-1"}, "slot"), ({}, "at least one")):
        with pytest.raises(Exception, match=says):
            sa.agent.run(bad)


def test_a_maestro_port_that_fails_mid_run_aborts_it_and_is_reopened_with_backoff(
        tmp_path: Path, world_factory: Callable[..., SimWorld], caplog: pytest.LogCaptureFixture) -> None:
    name, link = "sup3", tmp_path / "maestro"
    config = StationConfig(
        station=name, maestro=MaestroConfig(port=str(link), timeout_s=0.5),
        slots=[SlotConfig(slot=0, port=f"linecalsim://{name}/imu0"),
               SlotConfig(slot=1, port=f"linecalsim://{name}/imu1", adapter=FrameFormat())],
        supervision=SupervisionConfig(reopen_attempts=1000, backoff_first_s=0.05, backoff_max_s=0.2),
        simulator=SimConfig(time_scale=TIME_SCALE),
    )
    clock = ScaledClock(TIME_SCALE)
    world = world_factory(name, config, clock)
    servers = [_serve(world, "maestro", link)]
    attempts: queue.Queue[str] = queue.Queue()

    def reopen_servos(cfg: StationConfig) -> MaestroDriver:
        try:
            driver = open_maestro(cfg)
        except DeviceError as exc:
            attempts.put(f"failed: {exc}")
            raise
        attempts.put("opened")
        return driver

    pub = RecordingLink()
    imus = {s.slot: open_slot_imu(s) for s in config.slots}
    agent = StationAgent(config, open_maestro(config), imus, pub, clock, short_routine(),  # type: ignore[arg-type]
                         reopen_imu=open_slot_imu, reopen_servos=reopen_servos)
    real_move = agent.gimbal.move
    moves = 0

    def move_then_unplug(*args: object, **kwargs: object) -> object:
        nonlocal moves
        moves += 1
        if moves == 3:  # mid-run: the Maestro's USB goes (EIO on the open port, then no such file)
            servers[0].close()
            link.unlink()
        return real_move(*args, **kwargs)  # type: ignore[arg-type]

    agent.gimbal.move = move_then_unplug  # type: ignore[method-assign,assignment]
    pool = ThreadPoolExecutor(1)
    try:
        first = agent.run({0: "IMU-A0", 1: "IMU-A1"})
        assert not first.completed and f"Maestro on {link}" in first.reason, first.reason
        assert isinstance(pub.events[-1], RunAborted) and pub.events[-1].reason == first.reason
        assert not any(isinstance(e, RunCompleted) for e in pub.events)
        down = _state(pub.states, lambda s: s.health == "degraded")
        assert f"Maestro on {link}" in down.degraded_reason
        # reopened with backoff while the port is away: two attempts fail on the missing port
        for _ in range(2):
            assert attempts.get(timeout=60).startswith(f"failed: cannot open the Maestro port {str(link)!r}")
        assert not agent.healthy

        agent.gimbal.move = real_move  # type: ignore[method-assign]
        servers.append(_serve(world, "maestro", link))  # plugged in again, on another pty behind the same path
        second = pool.submit(agent.run, {0: "IMU-B0", 1: "IMU-B1"})
        try:
            outcome: RunOutcome = second.result(timeout=120)
        finally:
            agent.shutdown("test over")
        assert outcome.completed, outcome.reason
        while (got := attempts.get(timeout=10)) != "opened":
            assert got.startswith("failed: cannot open the Maestro port")
        healed = _state(pub.states, lambda s: s.health == "ok" and s.degraded_reason == "")
        # the reopens, counted in the state for the plant's monitoring (the console's per-station metrics)
        assert healed.counts is not None and healed.counts.reopens >= 1 and healed.counts.reopens_failed >= 2
        done = [e for e in pub.events if isinstance(e, RunCompleted)]
        assert [e.run_id for e in done] == [outcome.run_id] and min(done[0].blocks.values()) > 0
        assert agent.gimbal.servos is agent.servos and agent.servos is not None
    finally:
        pool.shutdown(wait=True)
        agent.close()
        for s in servers:
            s.close()
    # the backoff doubles from backoff_first_s to backoff_max_s while the port is away
    seconds = [float(v) for v in re.findall(r"opening again in ([0-9.]+) s", caplog.text)]
    assert seconds[:3] == [0.05, 0.1, 0.2] and set(seconds) <= {0.05, 0.1, 0.2}, seconds
