"""The station agent on the simulated gimbal (real drivers, real byte protocols, no bus): the same data
for the same seed whatever the load, timing marks on every segment, and the stillness checks."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np
import pytest

from shared.wire.messages import RunAborted, RunStarted, Segment, SegmentKind
from stations.config import StillnessConfig
from stations.routine import GridStep, RotationStep, Routine
from tests.stations.conftest import SimAgent, short_routine

SERIALS = {0: "U0", 1: "U1"}
HS785_DPS = 6 * 0.25 / 0.010 * 360 / 496  # the default roll and pan ramp: speed 6 over 1248..1744 us


def _busy(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():  # holds the interpreter, as other work in the process does
        x += 1


def _segment_table(segs: list[Segment]) -> list[tuple[object, ...]]:
    return [(s.index, s.kind, s.pose, s.rotation_angle_deg, [(r.slot, r.first_seq, r.end_seq) for r in s.ranges],
             s.t_first_s, s.t_end_s, s.expected_s) for s in segs]


def test_the_same_seed_gives_the_same_data_whatever_the_load_and_the_chunking(
        sim_agent: Callable[..., SimAgent]) -> None:
    quiet = sim_agent(seed=21)
    assert quiet.agent.run(SERIALS).completed
    stop = threading.Event()
    hogs = [threading.Thread(target=_busy, args=(stop,), daemon=True) for _ in range(2)]
    for h in hogs:
        h.start()
    try:
        busy = sim_agent(seed=21, time_scale=300.0, block_samples=37)  # slower, other blocks, other reads
        assert busy.agent.run(SERIALS).completed
    finally:
        stop.set()
        for h in hogs:
            h.join()
    assert _segment_table(quiet.link.segments()) == _segment_table(busy.link.segments())
    for slot in (0, 1):
        (s1, d1), (s2, d2) = quiet.link.raw(slot), busy.link.raw(slot)
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(d1, d2)
    # it was chunked differently: the blocks start at other samples (their number may happen to agree)
    starts = [[int(seq[0]) for seq, _ in sa.link.blocks[0]] for sa in (quiet, busy)]
    assert starts[0] != starts[1]


def test_segments_carry_the_station_clock_and_the_expected_duration(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(seed=2)
    assert sa.agent.run(SERIALS).completed
    segs = sa.link.segments()
    assert len(segs) == short_routine().segments_expected()
    for seg in segs:
        assert seg.t_first_s is not None and seg.t_end_s is not None and seg.expected_s is not None
        took = seg.t_end_s - seg.t_first_s
        if seg.kind is SegmentKind.STATIC:
            assert seg.expected_s == 0.5 and took == pytest.approx(0.5)
        elif seg.kind is not SegmentKind.ROTATION:
            assert seg.expected_s == 1.0 and took == pytest.approx(1.0)
        else:  # the pulse ramp at the axis speed, the settle time and one poll
            assert seg.expected_s == pytest.approx(180.0 / HS785_DPS + 0.3 + 0.02)
            assert seg.expected_s - 0.02 - 1e-6 <= took <= seg.expected_s + 1e-6
        for r in seg.ranges:  # the sample counts agree with the station clock
            assert (r.end_seq - r.first_seq) / took == pytest.approx(256.0, rel=0.01)
    rotations = [s for s in segs if s.kind is not SegmentKind.STATIC]
    for before, rot, after in zip(rotations[::3], rotations[1::3], rotations[2::3], strict=True):
        assert before.t_end_s == rot.t_first_s and rot.t_end_s == after.t_first_s  # contiguous


def test_rate_error_shows_against_the_station_clock(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(faults=[{"name": "rate-error", "slot": 0}])
    assert sa.agent.run(SERIALS).completed
    started = next(e for e in sa.link.events if isinstance(e, RunStarted))
    assert [s.rate_hz for s in started.slots] == [256.0, 256.0]  # what the units report
    n = {0: 0, 1: 0}
    t = 0.0
    for seg in sa.link.segments():
        assert seg.t_first_s is not None and seg.t_end_s is not None
        t += seg.t_end_s - seg.t_first_s
        for r in seg.ranges:
            n[r.slot] += r.end_seq - r.first_seq
    assert n[0] / t == pytest.approx(256.0 * 1.02, rel=2e-3)
    assert n[1] / t == pytest.approx(256.0, rel=2e-3)


def test_lag_stretches_the_rotation_it_hits_beyond_its_expected_duration(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(faults=[{"name": "lag", "gimbal_axis": "pan"}])
    assert sa.agent.run(SERIALS).completed
    for seg in sa.link.segments():
        assert seg.t_first_s is not None and seg.t_end_s is not None and seg.expected_s is not None
        took = seg.t_end_s - seg.t_first_s
        if seg.kind is SegmentKind.ROTATION and seg.rotation_axis == "z":
            # the first poll of the move lasted 5 s more: the ramp ended during it, then the settle time
            assert took == pytest.approx(5.0 + 0.02 + 0.3)
            assert took > seg.expected_s + 3.0
            r = seg.ranges[0]
            assert (r.end_seq - r.first_seq) / 256.0 == pytest.approx(took, abs=0.02)  # the IMU went on
        else:
            assert took <= seg.expected_s + 1e-6
    assert sa.world.lags_injected == 1


def test_a_pose_that_moves_twice_aborts_the_run_naming_pose_slot_and_figures(
        sim_agent: Callable[..., SimAgent], caplog: pytest.LogCaptureFixture) -> None:
    sa = sim_agent(faults=[{"name": "moved-pose"}])
    with caplog.at_level(logging.WARNING, "linecal.station"):
        outcome = sa.agent.run(SERIALS)
    assert not outcome.completed
    reason = outcome.reason
    assert "static pose 3 of 4 in step 0 (pan 0, roll 45, tilt 45 deg)" in reason
    assert "slot 0: gyro sd" in reason and "slot 1: gyro sd" in reason and "limit 50" in reason
    assert reason.count("gyro sd") == 4  # both measurements, both slots
    assert [e.reason for e in sa.link.events if isinstance(e, RunAborted)] == [reason]
    assert len(sa.link.segments()) == 3  # the poses before it; the moving one never published
    assert sum("measuring it again" in r.message for r in caplog.records) == 1


def test_a_pose_that_moved_once_is_measured_again_and_the_run_goes_on(
        sim_agent: Callable[..., SimAgent], caplog: pytest.LogCaptureFixture) -> None:
    sa = sim_agent(faults=[{"name": "moved-pose", "visits": 1}])
    with caplog.at_level(logging.WARNING, "linecal.station"):
        assert sa.agent.run(SERIALS).completed
    assert sum("measuring it again" in r.message for r in caplog.records) == 1
    static = [s for s in sa.link.segments() if s.kind is SegmentKind.STATIC]
    assert [s.pose.roll_deg for s in static] == [0, 0, 45, 45]
    assert static[3].t_first_s is not None and static[2].t_end_s is not None
    assert static[3].t_first_s > static[2].t_end_s + 1.0  # the second measurement: after the first dwell


ONE_POSE = Routine(steps=[GridStep(roll_deg=[45.0], tilt_deg=[45.0], dwell_s=1.0)])


def test_the_default_limits_pass_a_noisy_part_and_catch_a_small_swing(sim_agent: Callable[..., SimAgent]) -> None:
    from stations.sim.truth import UnitSpread

    noisy = UnitSpread(accel_noise_mps2=4 * 0.033, gyro_noise_dps=4 * 0.11)  # four times an MPU-9250
    sa = sim_agent(ONE_POSE, spread=noisy)
    assert sa.agent.run(SERIALS).completed
    swing = sim_agent(ONE_POSE, faults=[{"name": "moved-pose", "amplitude_deg": 0.5}])
    outcome = swing.agent.run(SERIALS)
    assert not outcome.completed and "gyro sd" in outcome.reason and "accelerometer" not in outcome.reason
    # the accelerometer limit alone catches a swing of several degrees
    no_gyro = StillnessConfig(gyro_sd_max_counts=1e9)
    big = sim_agent(ONE_POSE, stillness=no_gyro, faults=[{"name": "moved-pose", "amplitude_deg": 6.0}])
    outcome = big.agent.run(SERIALS)
    assert not outcome.completed and "accelerometer sd" in outcome.reason and "limit 300" in outcome.reason


def test_a_still_window_of_a_rotation_that_moves_aborts_the_run(sim_agent: Callable[..., SimAgent]) -> None:
    routine = Routine(steps=[RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=1.0)])
    sa = sim_agent(routine, faults=[{"name": "moved-pose", "pose": {"roll_deg": 90}, "gimbal_axis": "tilt"}])
    outcome = sa.agent.run(SERIALS)
    assert not outcome.completed
    assert "the still window after rotation x in step 0 (pan 0, roll 90, tilt 0 deg)" in outcome.reason
    assert sa.link.segments() == []  # none of the rotation's three segments went out
