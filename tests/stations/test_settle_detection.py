"""Settle detection on the simulated gimbal: a pose's dwell starts when the gyro says the gimbal is still,
at the latest after the ceiling; and the shipped fast routine through the real solver."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest

from bench.routine import FAST_ROUTINE, run_batch
from shared.errors import ConfigError
from shared.records import SensorCalibration
from shared.wire.messages import Segment, SegmentKind
from stations.config import StillnessConfig
from stations.routine import PosesStep, RotationStep, Routine, SettleDetection, load_routine
from stations.sim.physics import ServoModel
from tests.stations.conftest import SimAgent

SERIALS = {0: "U0", 1: "U1"}
GYRO_DPS_PER_COUNT = 1 / 65.5  # the simulated units' nominal gyro gain
#: A roll servo that rings for seconds after each move (damping 0.03 instead of 0.6).
RINGING = {"roll": ServoModel(slew_dps=180 / 1.7, natural_hz=10.0, damping=0.03)}
#: The ringing would fail the dwell's own stillness check; these tests look at when the dwell starts.
LENIENT = StillnessConfig(gyro_sd_max_counts=1e6, accel_sd_max_counts=1e6)


def _routine(settle: SettleDetection | None) -> Routine:
    return Routine(name="settle", settle=settle, steps=[
        PosesStep(poses_deg=[[0.0, 90.0, 0.0], [0.0, -90.0, 0.0], [0.0, 0.0, 0.0]], dwell_s=0.5),
        RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=0.5)])


def _detect(ceiling_s: float | None = None, sd_dps: float = 0.25) -> SettleDetection:
    return SettleDetection(gyro_sd_max_dps=sd_dps, window_s=0.05, ceiling_s=ceiling_s,
                           gyro_dps_per_count=GYRO_DPS_PER_COUNT)


def _starts(sa: SimAgent) -> list[float]:
    """When each static pose and still window began (station clock)."""
    assert sa.agent.run(SERIALS).completed
    segs: list[Segment] = sa.link.segments()
    return [s.t_first_s for s in segs if s.kind is not SegmentKind.ROTATION and s.t_first_s is not None]


def _rotation_ends(sa: SimAgent) -> list[float]:
    return [s.t_end_s - s.t_first_s for s in sa.link.segments()
            if s.kind is SegmentKind.ROTATION and s.t_end_s is not None and s.t_first_s is not None]


def test_a_still_gimbal_starts_its_dwell_early(sim_agent: Callable[..., SimAgent]) -> None:
    fixed = sim_agent(_routine(None), seed=4)
    detect = sim_agent(_routine(_detect()), seed=4)
    t_fixed, t_detect = _starts(fixed), _starts(detect)
    # the same moves on the same simulated servos, then 0.3 s settle or stillness: each start follows one
    # move, so each move's own gain is the growth of the lead
    lead = [a - b for a, b in zip(t_fixed, t_detect, strict=True)]
    gained = [lead[0]] + [b - a for a, b in itertools.pairwise(lead)]
    first, half_turn, quarter_turn, to_rotation, rotation = gained
    # the first move has no gyro mean at rest to compare with yet: the whole 0.3 s
    assert first == pytest.approx(0.0, abs=1e-6)
    # after a half turn the roll servo is still catching up with its pulse at its slew rate, steadily (no
    # spread) for 50 ms: at least two windows; after a quarter turn at least one
    assert 0.05 - 1e-6 <= half_turn <= 0.2 + 1e-6 and 0.05 - 1e-6 <= quarter_turn <= 0.25 + 1e-6, gained
    # a rotation's moves settle the whole time: the rest of a move would be missing from eq. 7's angle
    assert to_rotation == pytest.approx(0.0, abs=1e-6) and rotation == pytest.approx(0.0, abs=1e-6)
    assert _rotation_ends(detect) == pytest.approx(_rotation_ends(fixed), abs=1e-6)


def test_a_ringing_gimbal_waits_up_to_the_ceiling(sim_agent: Callable[..., SimAgent]) -> None:
    fixed = _starts(sim_agent(_routine(None), seed=4, servos=RINGING, stillness=LENIENT))
    ceiling = _starts(sim_agent(_routine(_detect()), seed=4, servos=RINGING, stillness=LENIENT))
    # the roll axis rings well past 0.3 s: no early start, never a longer wait than the fixed settle (after
    # the rotation too, where the servo first catches up with its pulse at a steady rate, then rings)
    assert ceiling == pytest.approx(fixed, abs=1e-6)
    longer = _starts(sim_agent(_routine(_detect(ceiling_s=0.6)), seed=4, servos=RINGING, stillness=LENIENT))
    assert longer[0] == pytest.approx(fixed[0] + 0.3, abs=1e-6)  # its own ceiling, when it gives one


def test_a_limit_below_the_gyro_noise_never_settles_early(sim_agent: Callable[..., SimAgent]) -> None:
    fixed = _starts(sim_agent(_routine(None), seed=4))
    # the simulated gyro's white noise is 0.11 deg/s: a window's sd is never under 0.05 deg/s
    noisy = _starts(sim_agent(_routine(_detect(sd_dps=0.05)), seed=4))
    assert noisy == pytest.approx(fixed, abs=1e-6)


def test_settle_detection_without_a_gyro_gain_is_refused(sim_agent: Callable[..., SimAgent]) -> None:
    no_gain = SettleDetection(gyro_sd_max_dps=0.25)
    with pytest.raises(ConfigError, match="product_file with a gyro gain_nominal, or gyro_dps_per_count"):
        sim_agent(_routine(no_gain))


def test_the_fast_routine_passes_through_the_real_solver() -> None:
    routine = load_routine(FAST_ROUTINE)
    batch = run_batch(routine, slots=2, seed=5)
    assert len(batch.fits) == 2
    for fit in batch.fits:
        for sensor in (fit.accel, fit.mag, fit.gyro):
            assert isinstance(sensor, SensorCalibration) and sensor.verdict.value == "PASS", sensor
        assert [c.name for c in fit.checks if c.passed is not True] == []
        # the still windows of the three rotations are static poses of the accelerometer fit
        static = sum(len(s.poses()) for s in routine.steps if isinstance(s, PosesStep))
        assert len(fit.dataset.poses_deg) == static + 6
    # the report's routine: 104 s; the fast one's poses between the axes (the full model's cross-axis terms)
    # and its z rotation by roll (gravity-referenced) cost it 14 s over its first 68
    assert batch.cycle_s <= 85.0



def test_a_rotation_runs_at_its_own_speed_and_gives_the_axis_its_speed_back(
        sim_agent: Callable[..., SimAgent]) -> None:
    routine = Routine(name="speed", steps=[
        RotationStep(axis="y", gimbal_axis="tilt", start_deg=-90, end_deg=90, still_s=0.5, speed=117)])
    sa = sim_agent(routine, seed=3)
    assert sa.agent.run(SERIALS).completed
    (rot,) = [s for s in sa.link.segments() if s.kind is SegmentKind.ROTATION]
    assert rot.t_end_s is not None and rot.t_first_s is not None and rot.expected_s is not None
    fast_dps = 117 * 0.25 / 0.010 * 180 / 2048  # the HS-645MG's slew, 257 deg/s
    configured_dps = 100 * 0.25 / 0.010 * 180 / 2048
    assert rot.expected_s == pytest.approx(180 / fast_dps + 0.3 + 0.02)
    took = rot.t_end_s - rot.t_first_s
    assert took <= rot.expected_s + 1e-6 and took < 180 / configured_dps + 0.3  # not at the configured speed
    tilt = sa.agent.config.gimbal.tilt
    assert sa.world.physics.channels[tilt.channel].speed == tilt.speed == 100
