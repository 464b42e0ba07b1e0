"""The independent checks: rotation angle from the other sensors, pose consistency, the clock."""

from __future__ import annotations

import numpy as np
import pytest

from services.calibration.crosscheck import (
    describe_rotation,
    pose_consistency,
    predicted_gravity,
    rotation_angle,
    sample_period,
    wrap_deg,
)
from shared.kinematics import mounting_matrix, rot_z
from tests.services.calibration.conftest import ACCEL_B, ACCEL_K, MAG_B, MAG_K, turning_unit

CALS = {"accel": (ACCEL_K, ACCEL_B), "mag": (MAG_K, MAG_B)}


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [180.0, 150.0, -180.0, 360.0])
def test_rotation_angle_is_the_angle_really_turned(rng: np.random.Generator, axis: int, angle: float) -> None:
    _, fields = turning_unit(rng, axis, angle)
    for cal in (True, False):
        got = rotation_angle(fields, axis, CALS["accel"] if cal else None, CALS["mag"] if cal else None)
        assert not isinstance(got, str), got
        assert got.sensor == ("mag" if axis == 2 else "accel")  # gravity is along z at the start pose
        assert got.method == ("calibrated" if cal else "ellipse")
        assert got.angle_deg == pytest.approx(angle, abs=0.3 if cal else 1.0), (cal, got)


def test_rotation_about_gravity_without_a_horizontal_field_cannot_be_measured(rng: np.random.Generator) -> None:
    _, fields = turning_unit(rng, 2, 180.0)
    fields[:, 3:6] = np.linalg.solve(MAG_K, np.array([0.0, 0.0, -1.0]) + MAG_B)  # a field along the axis too
    got = rotation_angle(fields, 2, CALS["accel"], CALS["mag"])
    assert isinstance(got, str) and "perpendicular" in got


def test_wrap() -> None:
    assert wrap_deg(190.0) == pytest.approx(-170.0)
    assert wrap_deg(-180.0) == pytest.approx(180.0)
    assert wrap_deg(30.0) == pytest.approx(30.0)


def _grid() -> np.ndarray:
    return np.array([[0.0, r, t] for r in range(-180, 181, 45) for t in range(-90, 91, 45)], dtype=float)


def test_pose_consistency_finds_a_unit_seated_rotated(rng: np.random.Generator) -> None:
    poses = _grid()
    configured = predicted_gravity(poses, mounting_matrix(0, 0, 0))
    ok = pose_consistency(configured * 9.81 + rng.normal(scale=0.003, size=configured.shape), configured)
    assert ok.worst_deg < 0.1 and ok.rotation_deg < 0.1
    assert describe_rotation(ok.rotation) == "not rotated"
    # The unit sits turned by 90 deg about its z axis: it reads gravity as S^T g.
    S = rot_z(90.0)
    seated = pose_consistency(configured @ S * 9.81, configured)
    assert seated.worst_deg == pytest.approx(90.0, abs=0.5)
    np.testing.assert_allclose(seated.rotation, S, atol=1e-9)
    assert describe_rotation(seated.rotation) == "90 deg about its +z axis"
    assert describe_rotation(rot_z(-90.0)) == "90 deg about its -z axis"
    assert "not a whole quarter turn" in describe_rotation(rot_z(45.0))


def test_sample_period_is_the_clock_against_the_sequence_numbers(rng: np.random.Generator) -> None:
    seq = np.arange(0, 25600, 256, dtype=float)
    t = 3.0 + seq * (1 / 256) * 1.02 + rng.normal(scale=1e-3, size=seq.size)  # 2 % fast clock, 1 ms jitter
    est = sample_period(seq, t)
    assert est is not None
    assert est.period_s == pytest.approx(1.02 / 256, rel=5 * est.sd_s * 256)
    # sd from the jitter: 1 ms on each of 100 marks over 100 s, relative sd ~ sqrt(12) 1 ms / (100 s sqrt(100))
    expected_rel = np.sqrt(12) * 1e-3 / (100 * 10)
    assert 0.5 * expected_rel < est.sd_s / est.period_s < 2 * expected_rel
    assert sample_period(seq[:2], t[:2]) is None
