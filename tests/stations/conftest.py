from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from shared.wire.messages import GimbalState, RunAborted, RunCompleted, RunStarted, RunVerified, Segment
from shared.wire.results import RunReport
from shared.wire.samples import SampleBlockHeader
from stations.agent import StationAgent
from stations.clock import VirtualClock
from stations.config import MaestroConfig, SlotConfig, StationConfig, StillnessConfig
from stations.imu.config import open_imu
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.maestro.driver import MaestroDriver
from stations.routine import Routine, default_routine, load_routine
from stations.runner import open_maestro, open_slot_imu
from stations.sim.pty_server import PtyServer
from stations.sim.world import SimConfig, SimDevice, SimWorld


class ManualClock:
    """A clock the test moves by hand: simulated devices produce exactly what that time implies."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds

    def real_seconds(self, seconds: float) -> float:
        return 0.0

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        self.t += max(seconds, 0.0)
        return not (stop is not None and stop.is_set())


@pytest.fixture
def served() -> Iterator[Callable[[SimDevice], PtyServer]]:
    """Serve simulated devices on ptys (the real drivers open them); all closed at the end of the test."""
    servers: list[PtyServer] = []

    def serve(device: SimDevice) -> PtyServer:
        servers.append(PtyServer(device))
        return servers[-1]

    yield serve
    for s in servers:
        s.close()


@pytest.fixture
def manual_clock() -> ManualClock:
    return ManualClock()


@dataclass
class RecordingLink:
    """Stands in for the bus: keeps every block and event the agent publishes."""

    blocks: dict[int, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    events: list[RunStarted | Segment | RunCompleted | RunAborted | RunVerified] = field(default_factory=list)
    #: Every gimbal state published, in order (the run's and the supervision's).
    states: queue.Queue[GimbalState] = field(default_factory=queue.Queue)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    #: Per event, whether the agent said it ends its run's retention (``ends_run``).
    ends_run: list[bool] = field(default_factory=list)
    answer: Callable[[str], RunReport | None] = field(default=lambda run_id: RunReport(
        station="?", run_id=run_id, status="failed", reason="no solver in this test"))

    def solver_present(self, timeout_s: float = 2.0) -> bool:
        return True

    def samples(self, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> None:
        with self._lock:
            self.blocks.setdefault(header.slot, []).append((seq.copy(), data.copy()))

    def event(self, event: RunStarted | Segment | RunCompleted | RunAborted | RunVerified,
              ends_run: bool = True) -> None:
        self.events.append(event)
        self.ends_run.append(ends_run)

    def wait_run_report(self, run_id: str, timeout_s: float, final: bool = True) -> RunReport | None:
        """The solver's word on a run: ``answer``'s (a test's fitted report, to verify), by default that the
        run failed: no solver fits here, so no verification follows a run."""
        return self.answer(run_id)

    def verified(self) -> list[RunVerified]:
        return [e for e in self.events if isinstance(e, RunVerified)]

    def state(self, state: GimbalState) -> None:
        self.states.put(state)

    def close(self) -> None:
        pass

    def segments(self) -> list[Segment]:
        return [e for e in self.events if isinstance(e, Segment)]

    def raw(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """Every published sample of the slot, in order: sequence numbers and raw counts."""
        with self._lock:
            parts = self.blocks.get(slot, [])
            return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))


def report_routine_file(directory: Path) -> Path:
    """The report's routine without the verification phase (``deploy/routine.toml`` up to its ``[verify]``), as
    a file in ``directory``: for stations whose runs no solver fits."""
    text = (Path(__file__).parents[2] / "deploy" / "routine.toml").read_text(encoding="utf-8")
    path = directory / "report-routine.toml"
    path.write_text(text.split("\n[verify]")[0], encoding="utf-8")
    assert load_routine(path) == default_routine(verify=False).model_copy(update={"description": load_routine(
        path).description})
    return path


@dataclass
class SimAgent:
    agent: StationAgent
    world: SimWorld
    clock: VirtualClock
    link: RecordingLink


def short_routine(dwell_s: float = 0.5, still_s: float = 1.0) -> Routine:
    """Four poses (one of them the ``moved-pose`` default) and a 180 deg rotation about x and z."""
    from stations.routine import GridStep, RotationStep

    return Routine(name="short", steps=[
        GridStep(roll_deg=[0.0, 45.0], tilt_deg=[0.0, 45.0], dwell_s=dwell_s),
        RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=still_s),
        RotationStep(axis="z", gimbal_axis="pan", start_deg=-90, end_deg=90, still_s=still_s),
    ])


@pytest.fixture
def sim_agent() -> Iterator[Callable[..., SimAgent]]:
    """A station agent with its real drivers on a simulated gimbal, publishing to a recorder (no bus)."""
    made: list[tuple[SimAgent, SimWorld]] = []
    count = 0

    def make(routine: Routine | None = None, *, time_scale: float = 2000.0, block_samples: int = 128,
             stillness: StillnessConfig | None = None, product_file: Path | None = None, **sim: object) -> SimAgent:
        nonlocal count
        count += 1
        name = f"agent{count}"
        config = StationConfig(
            station=name, maestro=MaestroConfig(port=f"linecalsim://{name}/maestro", timeout_s=1.0),
            slots=[SlotConfig(slot=0, port=f"linecalsim://{name}/imu0", block_samples=block_samples),
                   SlotConfig(slot=1, port=f"linecalsim://{name}/imu1", adapter=FrameFormat(),
                              block_samples=block_samples)],
            stillness=stillness or StillnessConfig(), product_file=product_file,
            simulator=SimConfig(time_scale=time_scale, **sim),  # type: ignore[arg-type]
        )
        assert config.simulator is not None
        clock = VirtualClock(time_scale)
        adapters: dict[int, LineFormat | FrameFormat] = {s.slot: s.adapter for s in config.slots}
        world = SimWorld(name, config.simulator, config.gimbal, adapters, clock).register()
        servos = MaestroDriver(config.maestro.port, timeout_s=config.maestro.timeout_s)
        imus = {s.slot: open_imu(s.port, s.adapter) for s in config.slots}
        pub = RecordingLink()
        agent = StationAgent(config, servos, imus, pub, clock, routine or short_routine(),  # type: ignore[arg-type]
                             reopen_imu=open_slot_imu, reopen_servos=open_maestro)
        made.append((SimAgent(agent, world, clock, pub), world))
        return made[-1][0]

    yield make
    for sa, world in made:
        sa.agent.close()
        world.unregister()
