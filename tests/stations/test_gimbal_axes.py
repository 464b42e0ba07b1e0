"""Axis mapping: angle <-> quarter-microseconds, for axes whose angle rises or falls with the pulse width."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from shared.wire.messages import Pose
from stations.gimbal import AngleOutOfRangeError, AxisConfig, GimbalConfig
from stations.routine import check_routine, default_routine

# a gear pair turns the roll axis the other way: -180 deg at the longest pulse
REVERSED = AxisConfig(channel=1, min_us=1248, max_us=1744, min_deg=180, max_deg=-180, speed=6)
FORWARD = AxisConfig(channel=1, min_us=1248, max_us=1744, min_deg=-180, max_deg=180, speed=6)


def test_a_reversed_axis_maps_angles_the_other_way() -> None:
    assert REVERSED.to_qus(180, "roll") == 1248 * 4
    assert REVERSED.to_qus(-180, "roll") == 1744 * 4
    assert REVERSED.to_qus(90, "roll") == 1372 * 4  # 90 deg is a quarter of the way from the short end
    assert FORWARD.to_qus(90, "roll") == 1620 * 4
    for qus in (1248 * 4, 1372 * 4, 1744 * 4, 6000):
        assert REVERSED.to_qus(REVERSED.to_deg(qus), "roll") == qus
    assert REVERSED.to_deg(1372 * 4) == pytest.approx(90.0)
    assert REVERSED.reversed and not FORWARD.reversed
    assert (REVERSED.low_deg, REVERSED.high_deg) == (-180, 180)


@pytest.mark.parametrize("axis", [REVERSED, FORWARD], ids=["reversed", "forward"])
def test_range_checks_hold_for_both_directions(axis: AxisConfig) -> None:
    for bad in (180.5, -180.5, 360.0):
        with pytest.raises(AngleOutOfRangeError, match=r"outside the axis range -180\.\.180 deg"):
            axis.to_qus(bad, "roll")


def test_configuration_errors() -> None:
    with pytest.raises(ValidationError, match="min_deg and max_deg must differ"):
        AxisConfig(channel=0, min_us=1000, max_us=2000, min_deg=10, max_deg=10)
    with pytest.raises(ValidationError, match="min_us < max_us"):
        AxisConfig(channel=0, min_us=2000, max_us=1000, min_deg=-90, max_deg=90)
    with pytest.raises(ValidationError, match=r"4095\.75"):
        AxisConfig(channel=0, min_us=1000, max_us=5000, min_deg=-90, max_deg=90)


def test_a_routine_checks_the_same_on_a_reversed_gimbal() -> None:
    normal = check_routine(default_routine(), GimbalConfig())
    reversed_roll = check_routine(default_routine(), GimbalConfig(roll=REVERSED))
    assert reversed_roll.problems == [] and reversed_roll.cycle_time_s == normal.cycle_time_s
    targets = GimbalConfig(roll=REVERSED).targets(Pose(roll_deg=-90))
    assert targets["roll"] == 1620 * 4
