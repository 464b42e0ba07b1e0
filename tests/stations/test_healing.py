"""Supervision counts what works, not what opens: an IMU that opens again but never streams (or fails at once)
still leads to ``lost`` after ``reopen_attempts``; only samples reset the count. The start-of-run wait for
the first samples ends at once on a stop. Fake IMU sources and servos (fixtures), the real agent and readers."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator

import pytest

from shared.errors import DeviceError
from shared.wire.messages import GimbalState, RunAborted, RunStarted
from stations.agent import RunOutcome, StationAgent
from stations.clock import Clock, ScaledClock
from stations.config import SlotConfig, StationConfig, SupervisionConfig
from stations.imu.base import AdapterStats, ImuSource, RawBlock
from stations.runner import open_maestro
from stations.supervision import FIRST_SAMPLE_WAIT_S
from tests.stations.conftest import ManualClock, RecordingLink, SimAgent, short_routine


class StreamingSource:
    """Delivers one sample per read, as an IMU that streams."""

    rate_hz = 256.0

    def __init__(self) -> None:
        self.stats = AdapterStats()
        self._seq = 0

    def read_available(self) -> RawBlock:
        self._seq += 1
        return RawBlock.of([self._seq], [[0, 0, 16384, 0, 0, 0, 300, 0, 400]])

    def close(self) -> None:
        pass


class SilentSource(StreamingSource):
    """Opens, and never sends anything (a wrong baud rate, a unit that does not stream)."""

    def read_available(self) -> RawBlock:
        return RawBlock.empty()


class BrokenSource(StreamingSource):
    """Opens, and fails on the first read (the port goes at once)."""

    def read_available(self) -> RawBlock:
        raise DeviceError("IMU on /dev/imu0: reading failed: Input/output error (errno 5)")


class IdleServos:
    """A servo controller that is never asked to move in these tests."""

    def set_target(self, channel: int, target_qus: int) -> None: ...
    def set_speed(self, channel: int, speed: int) -> None: ...
    def set_acceleration(self, channel: int, acceleration: int) -> None: ...
    def get_position(self, channel: int) -> int:
        return 6000
    def get_errors(self) -> list[str]:
        return []
    def go_home(self) -> None: ...
    def close(self) -> None: ...


class SolverWatch(RecordingLink):
    """Tells the test when the run asks for the solver: the step right before the first-sample wait."""

    def __init__(self) -> None:
        super().__init__()
        self.asked = threading.Event()

    def solver_present(self, timeout_s: float = 2.0) -> bool:
        self.asked.set()
        return True


Make = Callable[..., tuple[StationAgent, RecordingLink, list[ImuSource]]]


@pytest.fixture
def make_agent() -> Iterator[Make]:
    """An agent on fake sources; ``reopened`` lists every source the supervision opened, in order."""
    made: list[StationAgent] = []

    def make(first: ImuSource, reopen: Callable[[], ImuSource], *, attempts: int = 2, clock: Clock | None = None,
             publisher: RecordingLink | None = None) -> tuple[StationAgent, RecordingLink, list[ImuSource]]:
        config = StationConfig(station="heal", slots=[SlotConfig(slot=0, port="/dev/imu0")],
                               supervision=SupervisionConfig(reopen_attempts=attempts, backoff_first_s=0.01,
                                                             backoff_max_s=0.02))
        pub = publisher or RecordingLink()
        reopened: list[ImuSource] = []

        def reopen_imu(_slot: SlotConfig) -> ImuSource:
            reopened.append(reopen())
            return reopened[-1]

        agent = StationAgent(config, IdleServos(), {0: first}, pub, clock or ManualClock(),  # type: ignore[arg-type]
                             short_routine(), reopen_imu=reopen_imu, reopen_servos=open_maestro)
        made.append(agent)
        return agent, pub, reopened

    yield make
    for agent in made:
        agent.shutdown("test over")
        agent.close()


def _state(states: queue.Queue[GimbalState], match: Callable[[GimbalState], bool]) -> GimbalState:
    while True:
        st = states.get(timeout=30)
        if match(st):
            return st


@pytest.mark.parametrize(("source", "says"), [
    (SilentSource, f"opened again, but it sent no sample within {FIRST_SAMPLE_WAIT_S:g} s"),
    (BrokenSource, "Input/output error"),
], ids=["opens-but-silent", "opens-then-fails-at-once"])
def test_an_imu_that_opens_but_does_not_stream_still_leads_to_lost(make_agent: Make, source: type[StreamingSource],
                                                                  says: str) -> None:
    agent, _pub, reopened = make_agent(StreamingSource(), source, attempts=2)
    assert agent.readers[0].wait_first_sample(10)
    agent.readers[0].fail("the port went away")
    assert agent.lost.wait(60), "the agent never gave up on an IMU that opens but does not work"
    assert len(reopened) == 2 and all(isinstance(s, source) for s in reopened)
    assert "gave up after 2 failed attempts" in agent.lost_reason and says in agent.lost_reason, agent.lost_reason


def test_samples_flowing_again_reset_the_count_of_attempts(make_agent: Make) -> None:
    # each outage costs one failed attempt (a port that fails at once) before a working one: never two in a row
    sources = iter([BrokenSource(), StreamingSource(), BrokenSource(), StreamingSource()])
    agent, pub, reopened = make_agent(StreamingSource(), lambda: next(sources), attempts=2)
    assert agent.readers[0].wait_first_sample(10)
    for outage in range(2):
        agent.readers[0].fail(f"outage {outage}")
        _state(pub.states, lambda s: s.health == "degraded")
        _state(pub.states, lambda s: s.health == "ok")
        assert len(reopened) == 2 * (outage + 1)
    assert not agent.lost.is_set() and agent.healthy


@pytest.mark.parametrize("stop", ["shutdown", "abort"])
def test_the_wait_for_the_first_samples_ends_at_once_on_a_stop(make_agent: Make, stop: str) -> None:
    # on this clock the wait would last FIRST_SAMPLE_WAIT_S / 0.01 = 500 s of real time
    watch = SolverWatch()
    agent, pub, _ = make_agent(SilentSource(), SilentSource, clock=ScaledClock(0.01), publisher=watch)
    outcomes: queue.Queue[RunOutcome] = queue.Queue()
    runner = threading.Thread(target=lambda: outcomes.put(agent.run({0: "IMU-1"})), daemon=True)
    runner.start()
    assert watch.asked.wait(30)
    if stop == "shutdown":
        agent.shutdown("the station was stopped (SIGTERM)")  # what the station command's signal handler does
    else:
        agent.abort("stopped by the operator")
    outcome = outcomes.get(timeout=30)
    assert not outcome.completed
    assert outcome.reason == ("the station was stopped (SIGTERM)" if stop == "shutdown" else "stopped by the operator")
    assert not any(isinstance(e, RunStarted) for e in pub.events)
    assert isinstance(pub.events[-1], RunAborted) and pub.events[-1].reason == outcome.reason



def test_an_imu_of_an_empty_slot_that_fails_mid_run_does_not_abort_it(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent()
    agent = sa.agent
    real_move = agent.gimbal.move
    moves = 0

    def move_then_fail_slot_1(*args: object, **kwargs: object) -> object:
        nonlocal moves
        moves += 1
        if moves == 3:  # mid-run, the IMU of the slot the run does not use goes
            agent.readers[1].fail("the port went away")
        return real_move(*args, **kwargs)  # type: ignore[arg-type]

    agent.gimbal.move = move_then_fail_slot_1  # type: ignore[method-assign,assignment]
    outcome = agent.run({0: "IMU-0042"})
    assert outcome.completed, outcome.reason
    assert moves > 3
    # it is opened again all the same, and the next run may use it
    _state(sa.link.states, lambda s: s.health == "degraded" and "IMU slot 1" in s.degraded_reason)
    _state(sa.link.states, lambda s: s.health == "ok")
    agent.gimbal.move = real_move  # type: ignore[method-assign]
    both = agent.run({0: "IMU-0043", 1: "IMU-0044"})
    assert both.completed, both.reason
