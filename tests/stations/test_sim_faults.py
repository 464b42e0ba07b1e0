"""Each named fault of the simulator has its physical effect, and only that."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from shared.errors import ConfigError
from shared.wire.messages import Pose
from stations.clock import ScaledClock
from stations.gimbal import GimbalConfig
from stations.imu.line import LineFormat
from stations.sim.faults import FAULT_NAMES, Lag, MountedRotated, ServoWear, fault_named, fault_slot
from stations.sim.world import SimConfig, SimWorld
from tests.stations.test_sim_physics import calibrated, quiet_unit, world

GIMBAL = GimbalConfig()


def test_servo_short_stalls_30_deg_before_the_target_while_the_maestro_reports_it() -> None:
    w, g, clock = world(faults=[{"name": "servo-short", "gimbal_axis": "pan"}])
    g.move(Pose(pan_deg=-90))
    clock.sleep(1.0)
    start = w.physics.joint_deg("pan")
    g.move(Pose(pan_deg=90))  # completes: the Maestro's pulse is at the target
    clock.sleep(1.0)
    assert w.physics.position(GIMBAL.pan.channel) == GIMBAL.pan.to_qus(90, "pan")
    assert w.physics.joint_deg("pan") - start == pytest.approx(150.0, abs=0.4)
    g.move(Pose(pan_deg=0))  # the next move goes where it is sent
    clock.sleep(1.0)
    assert w.physics.joint_deg("pan") == pytest.approx(0.0, abs=0.2)
    g.move(Pose(roll_deg=90))  # other axes are free
    g.move(Pose(roll_deg=-90))
    clock.sleep(1.0)
    assert w.physics.joint_deg("roll") == pytest.approx(-90.0, abs=0.2)


def _roll_turn(w: SimWorld, g: object, clock: object) -> float:
    """The angle the roll joint turns from -90 to 90 deg commanded (the shipped routines' x rotation)."""
    g.move(Pose(roll_deg=-90))  # type: ignore[attr-defined]
    clock.sleep(1.0)  # type: ignore[attr-defined]
    start = w.physics.joint_deg("roll")
    g.move(Pose(roll_deg=90))  # type: ignore[attr-defined]
    clock.sleep(1.0)  # type: ignore[attr-defined]
    assert w.physics.position(GIMBAL.roll.channel) == GIMBAL.roll.to_qus(90, "roll")  # the Maestro says: there
    return w.physics.joint_deg("roll") - start


def test_servo_wear_turns_the_axis_further_every_run_from_its_start_run() -> None:
    w, g, clock = world(faults=[{"name": "servo-wear", "turn_error_per_run_deg": 0.05, "start_run": 2}],
                        pot_nonlinearity_deg=0.0)
    turns = []
    for run in range(6):
        if run:
            w.new_units(run)  # the next batch, as a station's run does
        turns.append(_roll_turn(w, g, clock))
        g.move(Pose())  # type: ignore[attr-defined]
    assert turns == pytest.approx([180.0, 180.0, 180.0, 180.05, 180.10, 180.15], abs=1e-4)
    g.move(Pose(roll_deg=45, tilt_deg=30))
    clock.sleep(1.0)
    assert w.physics.joint_deg("roll") == pytest.approx(45 * (1 + 3 * 0.05 / 180), abs=1e-4)  # a pose's share
    assert w.physics.joint_deg("tilt") == pytest.approx(30.0, abs=0.01)  # not worn (its pulse step: 0.007 deg)
    g.move(Pose())
    clock.sleep(1.0)
    assert w.physics.joint_deg("roll") == pytest.approx(0.0, abs=1e-6)  # home is home


def test_an_unworn_servo_turns_the_same_every_run() -> None:
    w, g, clock = world(pot_nonlinearity_deg=0.0)
    turns = []
    for run in range(3):
        if run:
            w.new_units(run)
        turns.append(_roll_turn(w, g, clock))
    assert turns == pytest.approx([180.0] * 3, abs=1e-4)


def _roll_during_dwell(w: SimWorld, g: object, clock: object, pose: Pose) -> np.ndarray:
    g.move(pose)  # type: ignore[attr-defined]
    t0 = clock.now()  # type: ignore[attr-defined]
    clock.sleep(1.0)  # type: ignore[attr-defined]
    w.physics.advance()
    return w.physics.angles_at(t0 + np.arange(0.0, 1.0, 0.002))[:, 1]


def test_moved_pose_swings_the_platform_during_the_dwell_at_every_visit_of_its_pose() -> None:
    w, g, clock = world(faults=[{"name": "moved-pose"}], pot_nonlinearity_deg=0.0)
    pose = Pose(roll_deg=45, tilt_deg=45)
    for _ in range(2):
        roll = _roll_during_dwell(w, g, clock, pose)
        assert roll.max() - 45.0 == pytest.approx(3.0, abs=0.01)  # the loose axis swings and comes back
        assert abs(roll[-1] - 45.0) < 1e-6
        roll = _roll_during_dwell(w, g, clock, Pose(roll_deg=45, tilt_deg=0))
        assert np.ptp(roll) < 1e-3  # another pose is still
    # measured again without moving away (the agent's second measurement) swings again
    roll = _roll_during_dwell(w, g, clock, pose)
    roll = _roll_during_dwell(w, g, clock, pose)
    assert roll.max() - 45.0 > 2.9


def test_moved_pose_can_be_limited_to_the_first_visits() -> None:
    w, g, clock = world(faults=[{"name": "moved-pose", "visits": 1}], pot_nonlinearity_deg=0.0)
    pose = Pose(roll_deg=45, tilt_deg=45)
    assert np.ptp(_roll_during_dwell(w, g, clock, pose)) > 2.9
    assert np.ptp(_roll_during_dwell(w, g, clock, pose)) < 1e-3


def test_rate_error_makes_2_percent_more_samples_per_simulated_second() -> None:
    w, _, clock = world(units={0: quiet_unit(), 1: quiet_unit()}, faults=[{"name": "rate-error", "slot": 0}])
    for slot in (0, 1):
        w.imus[slot].read_samples()  # the samples at power-on
    counts = [0, 0]
    for _ in range(20):
        clock.sleep(1.0)
        for slot in (0, 1):
            counts[slot] += len(w.imus[slot].read_samples()[0])
    assert counts[1] == 20 * 256
    assert counts[0] == pytest.approx(20 * 256 * 1.02, abs=1)
    assert w.truth[0].rate_error_ppm == pytest.approx(20000.0)  # the truth says so too


def test_mounted_rotated_turns_gravity_in_the_sensor_frame_by_90_deg_about_z() -> None:
    w, g, clock = world(units={0: quiet_unit(), 1: quiet_unit()}, faults=[{"name": "mounted-rotated", "slot": 0}],
                        pot_nonlinearity_deg=0.0)
    g.move(Pose(roll_deg=90, tilt_deg=45))
    clock.sleep(1.0)
    for slot in (0, 1):
        w.imus[slot].read_samples()
    clock.sleep(0.5)
    gs = [calibrated(w.truth[s].accel, w.imus[s].read_samples()[1][:, 0:3]).mean(axis=0) for s in (0, 1)]
    rotated, usual = gs
    assert np.linalg.norm(usual[:2]) > 5.0  # gravity has a large x-y part at this pose
    np.testing.assert_allclose(rotated, [usual[1], -usual[0], usual[2]], atol=0.01)  # Rz(90)^T g
    assert w.truth[0].mounting_error_deg == (0.0, 0.0, 90.0)


def test_lag_jumps_the_clock_inside_the_next_sleep_after_the_move_starts() -> None:
    w, g, clock = world(faults=[{"name": "lag", "gimbal_axis": "pan"}])
    g.move(Pose(pan_deg=-90))  # a 90 deg pan move: no lag
    assert w.lags_injected == 0
    w.physics.set_target(GIMBAL.pan.channel, GIMBAL.pan.to_qus(90, "pan"))  # 180 deg: the agent stalls
    t0 = clock.now()
    clock.sleep(0.02)
    assert clock.now() - t0 == pytest.approx(5.02)
    assert w.lags_injected == 1
    t1 = clock.now()
    clock.sleep(0.02)
    assert clock.now() - t1 == pytest.approx(0.02)
    assert w.physics.position(GIMBAL.pan.channel) == GIMBAL.pan.to_qus(90, "pan")  # the hardware went on


def test_faults_are_checked_against_the_station() -> None:
    slots: dict[int, LineFormat] = {0: LineFormat()}
    with pytest.raises(ConfigError, match="slot 3"):
        SimWorld("f", SimConfig(faults=[MountedRotated(slot=3)]), GIMBAL, slots)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="virtual clock"):
        SimWorld("f", SimConfig(faults=[Lag()]), GIMBAL, slots, ScaledClock(1.0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="tilt angle 120"):
        SimWorld("f", SimConfig(faults=[{"name": "moved-pose", "pose": {"tilt_deg": 120}}]),  # type: ignore[list-item]
                 GIMBAL, slots)  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        SimConfig(faults=[{"name": "servo-long"}])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="unknown fault"):
        fault_named("servo-long")
    assert [fault_slot(fault_named(n, 1)) for n in FAULT_NAMES] == [None, None, 1, 1, None, 1]
    assert fault_slot(ServoWear()) is None  # the gimbal's: every unit on it
    with pytest.raises(ValueError, match="unknown fault"):
        fault_named("servo-wear")  # many runs show it, not the demo's one
    with pytest.raises(ValidationError):
        SimConfig(faults=[{"name": "servo-wear", "per_run_deg": 0.1}])  # type: ignore[list-item]
