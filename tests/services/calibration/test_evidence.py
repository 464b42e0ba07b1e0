"""The independent checks as record checks: each one fails on the fault it is there to catch."""

from __future__ import annotations

import numpy as np
import pytest

from services.calibration.crosscheck import predicted_gravity
from services.calibration.evidence import pose_checks, stillness_checks, timing_checks
from shared.kinematics import mounting_matrix, rot_z
from shared.limits import CheckLimits
from shared.sensor_model import SensorKind
from shared.unit_dataset import SegmentTime, Stillness, Timing, UnitDataset
from tests.services.calibration.conftest import ACCEL_B, ACCEL_K, GYRO_K

LIMITS = CheckLimits()
POSES = np.array([[0.0, r, t] for r in range(-180, 181, 45) for t in range(-90, 91, 45)], dtype=float)


def _dataset(accel_raw: np.ndarray, mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> UnitDataset:
    n = len(accel_raw)
    return UnitDataset(unit_serial="U1", slot=0, poses_deg=POSES[:n], accel=accel_raw, mag=np.zeros((n, 3)),
                       gyro={}, rate_hz=256.0, ranges={k: None for k in SensorKind}, mounting_deg=mounting_deg)


def _accel_raw(rng: np.random.Generator, seat: np.ndarray) -> np.ndarray:
    g = predicted_gravity(POSES, mounting_matrix(0, 0, 0)) @ seat * 9.81  # a unit seated rotated by ``seat``
    return np.linalg.solve(ACCEL_K, (g + ACCEL_B).T).T + rng.normal(scale=2.0, size=g.shape)


def _by_name(checks: list) -> dict:  # type: ignore[type-arg]
    return {c.name: c for c in checks}


def test_pose_consistency_passes_as_configured_and_names_a_rotated_seat(rng: np.random.Generator) -> None:
    cal = (ACCEL_K, ACCEL_B)
    ok = _by_name(pose_checks(_dataset(_accel_raw(rng, np.eye(3))), cal, LIMITS))
    assert ok["pose_angle_max"].passed and ok["pose_angle_max"].value < 0.1
    assert ok["pose_angle_rms"].passed
    bad = _by_name(pose_checks(_dataset(_accel_raw(rng, rot_z(90.0))), cal, LIMITS))
    assert bad["pose_angle_max"].failed and bad["pose_angle_max"].value == pytest.approx(90.0, abs=1.0)
    assert "rotated 90 deg about its +z axis" in bad["pose_angle_max"].detail
    # configured as it sits: consistent again
    seated = _by_name(pose_checks(_dataset(_accel_raw(rng, rot_z(90.0)), (0.0, 0.0, 90.0)), cal, LIMITS))
    assert seated["pose_angle_max"].passed
    # a small misalignment within the limit passes; the rms limit catches a moderate one everywhere
    tilted = _by_name(pose_checks(_dataset(_accel_raw(rng, rot_z(2.0) @ mounting_matrix(2.0, 0, 0))), cal,
                                  LIMITS))
    assert tilted["pose_angle_max"].passed is (tilted["pose_angle_max"].value <= LIMITS.pose_angle_max_deg)
    assert 1.0 < tilted["pose_angle_max"].value < 3.0
    assert pose_checks(_dataset(_accel_raw(rng, np.eye(3))), None, LIMITS)[0].passed is None  # not done


def _timing(measured: float | None, segments: tuple[SegmentTime, ...] = ()) -> Timing:
    return Timing(nominal_period_s=1 / 256, measured_period_s=measured, measured_sd_s=1e-9, marks=80,
                  segments=segments)


def test_sample_period_against_the_station_clock() -> None:
    assert _by_name(timing_checks(_timing(1 / 256 * (1 + 2e-4)), LIMITS))["sample_period"].passed
    fast = _by_name(timing_checks(_timing(1 / 256 / 1.02), LIMITS))["sample_period"]  # 2 % more samples per s
    assert fast.failed and fast.value == pytest.approx(1 / 1.02 - 1)
    assert _by_name(timing_checks(_timing(None), LIMITS))["sample_period"].passed is None


def test_segment_time_against_the_prediction() -> None:
    on_time = (SegmentTime(segment=0, kind="static", samples=256, expected_s=1.0),
               SegmentTime(segment=1, kind="rotation", samples=512 + 40, expected_s=2.0))
    assert _by_name(timing_checks(_timing(1 / 256, on_time), LIMITS))["segment_time"].passed
    stalled = (*on_time, SegmentTime(segment=2, kind="rotation", samples=256 * 7, expected_s=2.0))
    check = _by_name(timing_checks(_timing(1 / 256, stalled), LIMITS))["segment_time"]
    assert check.failed and check.value == pytest.approx(5.0) and "segment 2 (rotation)" in check.detail


def _still(i: int, kind: str = "static", gyro_sd: float = 7.0, gyro_mean: float = 0.0,
           accel_sd: float = 55.0) -> Stillness:
    return Stillness(segment=i, kind=kind, mid_seq=300.0 * i, gyro_mean=np.array([100.0 + gyro_mean, -50.0, 20.0]),
                     gyro_sd=np.full(3, gyro_sd), accel_sd=np.full(3, accel_sd))


def test_stillness_catches_a_moving_pose() -> None:
    gyro, accel = (GYRO_K, np.zeros(3)), (ACCEL_K, ACCEL_B)
    still = (*(_still(i) for i in range(20)), _still(20, "still_before"))
    assert all(c.passed for c in stillness_checks(still, gyro, accel, LIMITS))
    shaking = (*still[:5], _still(5, gyro_sd=60.0), *still[6:])  # 0.9 deg/s of spread
    assert _by_name(stillness_checks(shaking, gyro, accel, LIMITS))["still_gyro_sd"].failed
    creeping = (*still[:5], _still(5, gyro_mean=130.0), *still[6:])  # a steady 2 deg/s at one pose
    check = _by_name(stillness_checks(creeping, gyro, accel, LIMITS))["still_gyro_rate"]
    assert check.failed and "segment 5" in check.detail
    swaying = (*still[:5], _still(5, accel_sd=400.0), *still[6:])  # 0.24 m/s^2 of spread
    assert _by_name(stillness_checks(swaying, gyro, accel, LIMITS))["still_accel_sd"].failed
    # a bias that drifts steadily over the run is no motion
    drifting = tuple(_still(i, gyro_mean=3.0 * i) for i in range(20))
    assert _by_name(stillness_checks(drifting, gyro, accel, LIMITS))["still_gyro_rate"].passed


def test_a_dataset_without_a_sample_counter_says_so(rng: np.random.Generator) -> None:
    from dataclasses import replace

    from services.calibration.evidence import unit_checks
    from shared.records import FitFailure
    from shared.sensor_model import GainModel

    d = _dataset(_accel_raw(rng, np.eye(3)))
    none = FitFailure(sensor=SensorKind.ACCEL, model=GainModel.DIAGONAL, reason="x")
    names = {c.name: c for c in unit_checks(replace(d, counter=False), none, none, LIMITS)}
    assert names["sample_counter"].passed is None and "lost whole" in names["sample_counter"].detail
    assert "sample_counter" not in {c.name for c in unit_checks(replace(d, counter=True), none, none, LIMITS)}
