"""The gimbal's travel times: a move's pulse ramp and the servos' lag behind it, pose by pose and for every pair
at once (the routine design's), an axis's top speed, settle detection's windows."""

from __future__ import annotations

import numpy as np
import pytest

from shared.wire.messages import Pose
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import (
    UNLIMITED_MOVE_S,
    ServoTiming,
    detected_settle_s,
    pulse_ramp_matrix,
    pulse_ramp_s,
    speed_dps,
    top_speed,
)

GIMBAL = GimbalConfig()
SERVOS = ServoTiming(slew_dps={"pan": 105.9, "roll": 105.9, "tilt": 257.1}, ring_s=0.106)


@pytest.mark.parametrize("servos", [None, SERVOS, ServoTiming(slew_dps={"roll": 90.0})])
@pytest.mark.parametrize("gimbal", [GIMBAL, GIMBAL.model_copy(update={"pan": GIMBAL.pan.model_copy(
    update={"speed": 0})})], ids=["speeds", "pan-unlimited"])
def test_every_pair_at_once_is_each_move_alone(servos: ServoTiming | None, gimbal: GimbalConfig) -> None:
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.choice([-180, -90, 0, 45, 180], 12), rng.choice([-135, 0, 90], 12),
                         rng.choice([-90, 0, 45], 12)]).astype(float)
    b = a[::-1].copy()
    b[3] = a[3]  # a move that goes nowhere
    ramp, lag = pulse_ramp_matrix(gimbal, a, b, servos)
    for i, j in np.ndindex(ramp.shape):
        one = pulse_ramp_s(gimbal, Pose(pan_deg=a[i, 0], roll_deg=a[i, 1], tilt_deg=a[i, 2]),
                           Pose(pan_deg=b[j, 0], roll_deg=b[j, 1], tilt_deg=b[j, 2]), servos)
        assert (ramp[i, j], lag[i, j]) == pytest.approx(one, abs=1e-12)


def test_a_servo_slower_than_its_pulse_lags_and_an_unlimited_axis_moves_at_its_slew() -> None:
    roll_dps = speed_dps(GIMBAL, "roll", 6)
    ramp, lag = pulse_ramp_s(GIMBAL, Pose(), Pose(roll_deg=180), ServoTiming(slew_dps={"roll": 100.0}))
    assert ramp == pytest.approx(180 / roll_dps) and lag == pytest.approx(180 / 100.0 - 180 / roll_dps)
    free = GIMBAL.model_copy(update={"tilt": GIMBAL.tilt.model_copy(update={"speed": 0})})
    assert pulse_ramp_s(free, Pose(), Pose(tilt_deg=90), ServoTiming(slew_dps={"tilt": 180.0}))[0] == 0.5
    assert pulse_ramp_s(free, Pose(), Pose(tilt_deg=90))[0] == UNLIMITED_MOVE_S


def test_top_speed_ramps_the_pulse_as_fast_as_the_servo_slews() -> None:
    # tilt: speed 100 ramps at 220 deg/s, the HS-645MG slews at 257: 118 is the first speed at least as fast
    assert top_speed(GIMBAL, "tilt", SERVOS) == 118
    assert speed_dps(GIMBAL, "tilt", 117) < 257.1 <= speed_dps(GIMBAL, "tilt", 118)
    # roll: speed 6 ramps at 109 deg/s, already faster than the HS-785HB's 106
    assert top_speed(GIMBAL, "roll", SERVOS) == 6
    assert top_speed(GIMBAL, "tilt", None) == 100  # no slew rate known: the configured speed


def test_settle_detection_passes_at_the_first_window_after_the_servos_are_calm() -> None:
    assert detected_settle_s(0.05, 0.3, 0.106) == pytest.approx(0.2)  # calm in the third window: the fourth passes
    assert detected_settle_s(0.05, 0.3, 0.0) == pytest.approx(0.05)
    assert detected_settle_s(0.05, 0.3, 1.0) == 0.3  # at most the ceiling
