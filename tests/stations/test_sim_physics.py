"""The simulator does what the fits do not assume, and its truth is what it simulates with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.kinematics import rot_x
from shared.wire.messages import Pose
from stations.clock import VirtualClock
from stations.gimbal import Gimbal, GimbalConfig
from stations.imu.line import LineFormat
from stations.sim.maestro_fake import COMMANDS_KEPT
from stations.sim.physics import GimbalPhysics
from stations.sim.truth import Environment, SensorTruth, UnitSpread, UnitTruth, random_unit
from stations.sim.world import SimConfig, SimWorld

GIMBAL = GimbalConfig()


class PhysicsServos:
    """The gimbal's servo controller straight onto the physics (the byte protocol has its own tests)."""

    def __init__(self, physics: GimbalPhysics) -> None:
        self.physics = physics

    def set_target(self, channel: int, target_qus: int) -> None:
        self.physics.set_target(channel, target_qus)

    def set_speed(self, channel: int, speed: int) -> None:
        self.physics.set_speed(channel, speed)

    def set_acceleration(self, channel: int, acceleration: int) -> None:
        self.physics.set_acceleration(channel, acceleration)

    def get_position(self, channel: int) -> int:
        return self.physics.position(channel)

    def get_errors(self) -> list[str]:
        return []

    def go_home(self) -> None:
        self.physics.go_home()

    def close(self) -> None:
        pass


def world(seed: int = 0, **cfg: object) -> tuple[SimWorld, Gimbal, VirtualClock]:
    clock = VirtualClock(1e9)  # no pacing: as fast as the machine goes
    w = SimWorld("phys", SimConfig(seed=seed, **cfg), GIMBAL, {0: LineFormat(), 1: LineFormat()}, clock)  # type: ignore[arg-type]
    g = Gimbal(GIMBAL, PhysicsServos(w.physics), clock)
    g.configure()
    return w, g, clock


def quiet_unit(gyro_gain: float = 1 / 65.5, **extra: object) -> UnitTruth:
    """No noise, no drift: every count follows from the truth alone."""
    def sensor(gain: float, bias: list[float], rails: tuple[int, int] = (-2**31, 2**31 - 1)) -> SensorTruth:
        return SensorTruth(gain=np.diag([gain, gain * 1.01, gain * 0.99]).tolist(), bias=bias, noise_sd=0.0,
                           range=rails)
    return UnitTruth(accel=sensor(9.81 / 16384, [0.1, -0.2, 0.05]), gyro=sensor(gyro_gain, [1.5, -0.7, 0.3]),
                     mag=sensor(1 / 534, [0.2, 0.1, -0.3]), **extra)  # type: ignore[arg-type]


def calibrated(truth: SensorTruth, raw: np.ndarray) -> np.ndarray:
    return np.asarray(raw, dtype=float) @ truth.K.T - truth.b


def test_servo_overshoots_and_rings_then_settles_within_the_settle_time() -> None:
    for axis, span in (("roll", 90.0), ("tilt", 90.0), ("pan", 180.0)):
        w, g, clock = world(pot_nonlinearity_deg=0.0)
        ch = GIMBAL.axis(axis).channel
        target = GIMBAL.axis(axis).to_qus(span / 2, axis)
        g.move(Pose(**{f"{axis}_deg": -span / 2}))
        clock.sleep(2.0)
        w.physics.set_target(ch, target)
        while w.physics.position(ch) != target:  # the Maestro's pulse ramps at the axis speed
            clock.sleep(0.001)
        t_reach = clock.now()
        clock.sleep(1.0)
        w.physics.advance()
        t = t_reach + np.arange(0, 1.0, 0.001)
        joint = w.physics.angles_at(t)[:, ("pan", "roll", "tilt").index(axis)]
        final = span / 2
        assert joint.max() - final > 0.05, f"{axis}: under-damped servos overshoot a little"
        assert joint.max() - final < 2.0, axis
        settled = np.abs(joint[t - t_reach >= GIMBAL.settle_s] - final)
        assert settled.max() < 1e-3, f"{axis}: still moving {settled.max():.2g} deg after the settle time"


def test_a_180_deg_rotation_really_turns_180_within_0_4_deg() -> None:
    turns = []
    for seed in range(40):
        w, g, clock = world(seed)
        for axis in ("roll", "pan"):
            g.move(Pose(**{f"{axis}_deg": -90.0}))
            clock.sleep(1.0)
            start = w.physics.joint_deg(axis)
            g.move(Pose(**{f"{axis}_deg": 90.0}))
            clock.sleep(1.0)
            turns.append(w.physics.joint_deg(axis) - start)
            g.move(Pose())
    err = np.abs(np.array(turns) - 180.0)
    assert err.max() < 0.4  # the pot non-linearity's worst case is twice its 0.19 deg amplitude
    assert err.max() > 0.25 and np.sqrt(np.mean(err**2)) > 0.1  # and it is really there


def test_a_unit_samples_at_its_own_rate() -> None:
    w, _, clock = world(units={0: quiet_unit(rate_error_ppm=500.0), 1: quiet_unit()})
    w.imus[0].read_samples()
    w.imus[1].read_samples()
    fast = slow = 0
    for _ in range(100):
        clock.sleep(1.0)
        fast += len(w.imus[0].read_samples()[0])
        slow += len(w.imus[1].read_samples()[0])
    assert slow == 25600
    assert fast in (25612, 25613)  # 256 Hz * (1 + 500 ppm) over 100 simulated seconds


def test_the_default_spread_of_the_mismatches() -> None:
    units = [random_unit(np.random.default_rng(i), UnitSpread(), Environment()) for i in range(400)]
    assert 22 < np.std([u.rate_error_ppm for u in units]) < 38  # sd 30 ppm
    assert 0.15 < np.std([u.gyro_warmup_dps for u in units]) < 0.27  # sd 0.2 deg/s
    assert {u.gyro_warmup_tau_s for u in units} == {40.0}


def test_gyro_rates_integrate_to_the_angle_actually_turned_not_the_commanded_one() -> None:
    truth = quiet_unit(gyro_gain=1e-4, rate_error_ppm=300.0)  # fine quantisation, an oscillator 300 ppm fast
    w, g, clock = world(seed=3, units={0: truth})
    imu = w.imus[0]
    g.move(Pose(roll_deg=-90))
    clock.sleep(0.5)
    imu.read_samples()
    start = w.physics.joint_deg("roll")
    g.move(Pose(roll_deg=90))
    clock.sleep(0.5)
    _, raw = imu.read_samples()
    turned = w.physics.joint_deg("roll") - start
    rate = calibrated(truth.gyro, raw[:, 3:6])
    integral = float(np.linalg.norm(rate.sum(axis=0))) / imu.true_rate_hz  # about the roll joint's axis
    assert abs(turned - 180.0) > 0.05  # this gimbal's pot: the joint does not turn what was commanded
    assert integral == pytest.approx(turned, abs=2e-3)
    # a fit that takes the nominal period sees the oscillator's error
    assert integral * imu.true_rate_hz / 256.0 == pytest.approx(turned * (1 + 300e-6), abs=2e-3)


def test_gyro_bias_warm_up_is_not_linear_yet_eq8_interpolates_it_well() -> None:
    truth = quiet_unit(gyro_gain=1e-5, gyro_warmup_dps=[0.6, -0.6, 0.3], gyro_warmup_tau_s=40.0)
    w, _, clock = world(units={0: truth})
    imu = w.imus[0]
    clock.sleep(6.0)
    _, raw = imu.read_samples()
    b = calibrated(truth.gyro, raw[:, 3:6])[:, 0] + truth.gyro.bias[0]  # the bias itself (no motion)
    n = 512  # 2 s: still, "rotation", still, as eq. 8 sees them
    before, during, after = b[:n].mean(), b[n:2 * n], b[2 * n:3 * n].mean()
    interp = before + np.arange(n) / n * (after - before)
    error_deg = abs((during - interp).sum() / 256.0)
    assert error_deg > 1e-4  # a straight line does not follow it ...
    assert error_deg < 1e-4 * 180.0  # ... but eq. 8 stays good to well under 0.1 % of a 180 deg rotation
    assert b[-1] - b[0] == pytest.approx(0.6 * (1 - math.exp(-6.0 / 40.0)), rel=1e-3)


def test_units_have_small_cross_axis_terms_by_default() -> None:
    rel = []
    for i in range(200):
        u = random_unit(np.random.default_rng(i), UnitSpread(), Environment())
        K = u.gyro.K
        rel.extend((K[~np.eye(3, dtype=bool)] / np.mean(np.diag(K))).tolist())
    assert 0.0010 < np.std(rel) < 0.0025  # sd 0.002 of the nominal gain, symmetric (halved by the average)


def test_the_counts_follow_from_the_written_truth_exactly() -> None:
    truth = quiet_unit()
    w, g, clock = world(units={0: truth}, pot_nonlinearity_deg=0.0)
    g.move(Pose(roll_deg=90))
    clock.sleep(1.0)
    w.imus[0].read_samples()
    clock.sleep(0.1)
    _, raw = w.imus[0].read_samples()
    env = Environment()
    g_sensor = rot_x(90).T @ np.array([0.0, 0.0, env.gravity_mps2])
    incl = math.radians(env.inclination_deg)
    b_sensor = rot_x(90).T @ np.array([math.cos(incl), 0.0, -math.sin(incl)])
    for cols, sensor, c in ((slice(0, 3), truth.accel, g_sensor), (slice(3, 6), truth.gyro, np.zeros(3)),
                            (slice(6, 9), truth.mag, b_sensor)):
        expected = np.rint(np.linalg.solve(sensor.K, c + sensor.b))
        assert np.all(np.abs(raw[:, cols] - expected) <= 1), sensor  # rounding at the last digit at most
        assert np.mean(raw[:, cols] == expected) > 0.99


def test_reading_in_chunks_of_any_size_gives_the_same_samples() -> None:
    runs = []
    for chunk_s in (0.01, 0.37):
        w, g, clock = world(seed=5)
        seq: list[np.ndarray] = []
        data: list[np.ndarray] = []
        for i, pose in enumerate((Pose(roll_deg=45, tilt_deg=-45), Pose(roll_deg=-90), Pose(pan_deg=90, tilt_deg=30))):
            g.command(pose)  # at 0, 2 and 4 s in both runs
            while clock.now() < 2.0 * (i + 1) - 1e-9:
                clock.sleep(min(chunk_s, 2.0 * (i + 1) - clock.now()))
                s, d = w.imus[0].read_samples()
                w.imus[1].read_samples()
                seq.append(s)
                data.append(d)
        runs.append((np.concatenate(seq), np.vstack(data)))
    (s1, d1), (s2, d2) = runs
    assert len(s1) == len(s2) > 1500
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(d1, d2)
    assert np.ptp(d1[:, 3]) > 1000  # the gimbal moved: the gyro saw it


def test_memory_stays_bounded() -> None:
    w, g, clock = world(keep_s=5.0)
    for i in range(200):
        g.command(Pose(roll_deg=45.0 * (i % 3), tilt_deg=-45.0 * (i % 2)))
        clock.sleep(2.0)
        w.physics.advance()
    assert len(w.physics._hist) == 2 * 5 * 1000  # the history array never grew
    clock.sleep(500.0)  # nobody reads for a long still stretch
    w.imus[0].read_samples()
    assert len(w.physics._hist) == 2 * 5 * 1000
    for _ in range(3 * COMMANDS_KEPT):
        w.maestro.write(bytes([0x84, 0x01, 0x70, 0x2E]))
    assert len(w.maestro.commands_seen) == COMMANDS_KEPT
