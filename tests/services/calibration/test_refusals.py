"""Every refusal: a reason in words, and no numbers."""

from __future__ import annotations

import numpy as np
import pytest

from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.records import FitFailure, Verdict
from shared.sensor_model import GainModel, SensorKind
from tests.services.calibration.conftest import static_raw

K = np.diag([6e-4, 6e-4, 6e-4])
B = np.array([0.1, -0.1, 0.05])


def _refused(result: object, *words: str) -> str:
    assert isinstance(result, FitFailure), result
    assert result.verdict is Verdict.ERROR
    for w in words:
        assert w in result.reason, result.reason
    return result.reason


def test_nan_and_inf_samples_are_refused_with_their_rows(rng: np.random.Generator) -> None:
    raw = static_raw(rng, K, B, 9.8)
    raw[3, 1] = np.nan
    raw[7, 2] = np.inf
    _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0], "NaN or infinite", "data rows 4, 8")


def test_fewer_poses_than_parameters(rng: np.random.Generator) -> None:
    raw = static_raw(rng, K, B, 9.8, n=5)
    _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0], "5 pose(s) for 6")
    raw = static_raw(rng, K, B, 9.8, n=8)
    _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw, model=GainModel.FULL)])[0], "8 pose(s) for 9")


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_poses_in_one_plane_name_the_unobservable_axis(rng: np.random.Generator, axis: int) -> None:
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    d = np.zeros((24, 3))
    others = [a for a in range(3) if a != axis]
    d[:, others[0]] = np.cos(angles)
    d[:, others[1]] = np.sin(angles)
    raw = np.linalg.solve(K, (9.8 * d + B).T).T + rng.normal(scale=1.0, size=d.shape)
    reason = _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0], "not excited")
    assert f"axis {'xyz'[axis]} is not excited" in reason


def test_saturated_values_at_the_rails(rng: np.random.Generator) -> None:
    raw = np.clip(static_raw(rng, np.diag([1e-3, 1e-3, 1e-3]), B, 9.8), -9000, 9000)
    _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw, raw_range=(-9000, 9000))])[0],
             "saturated", "[-9000, 9000]")
    # the same data without a configured range are not checked for saturation
    assert not isinstance(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0], FitFailure)


def test_points_not_on_an_ellipsoid(rng: np.random.Generator) -> None:
    s, h = np.meshgrid(np.linspace(0, 2 * np.pi, 9), np.linspace(-1.5, 1.5, 6))
    s, h = s.ravel(), h.ravel()  # a hyperboloid x^2 + y^2 - z^2 = 1: no gain and bias make it a sphere
    raw = 1000 * np.column_stack([np.cosh(h) * np.cos(s), np.cosh(h) * np.sin(s), np.sinh(h)])
    _refused(FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0], "do not lie on an ellipsoid")


def test_a_cloud_of_points_fits_badly_and_fails(rng: np.random.Generator) -> None:
    raw = rng.uniform(-1000, 1000, size=(45, 3))  # not a sensor in a field: numbers, but a FAIL
    res = FieldFitter().fit([FieldJob(SensorKind.ACCEL, raw)])[0]
    if isinstance(res, FitFailure):
        assert "ellipsoid" in res.reason or "degenerate" in res.reason
    else:
        assert res.verdict is Verdict.FAIL
        assert "rms" in {c.name for c in res.checks if not c.passed}


def test_gyro_without_stationary_rows() -> None:
    t = np.linspace(0, np.pi, 200)
    raw = np.column_stack([np.sin(t) * 3000 + 400, np.zeros_like(t), np.zeros_like(t)])
    raw = raw[20:]  # the file starts in the middle of the motion: no stationary mean first
    _refused(GyroFitter().fit([GyroJob({0: GyroRotation(raw, 180.0, 0.01)})])[0], "not stationary means")


def test_gyro_too_short_and_nan() -> None:
    _refused(GyroFitter().fit([GyroJob({0: GyroRotation(np.zeros((2, 3)), 180.0, 0.01)})])[0],
             "at least 3 rows")
    raw = np.zeros((50, 3))
    raw[10:40, 0] = 1000
    raw[20, 2] = np.nan
    _refused(GyroFitter().fit([GyroJob({0: GyroRotation(raw, 180.0, 0.01)})])[0], "NaN", "data rows 21")


def test_gyro_saturated_during_rotation() -> None:
    raw = np.zeros((60, 3))
    raw[10:50, 1] = 32767
    _refused(GyroFitter().fit([GyroJob({1: GyroRotation(raw, 180.0, 0.01)}, raw_range=(-32768, 32767))])[0],
             "axis y is saturated")


def test_full_gyro_needs_three_rotations() -> None:
    raw = np.zeros((60, 3))
    raw[10:50, 0] = 1000
    _refused(GyroFitter().fit([GyroJob({0: GyroRotation(raw, 180.0, 0.01)}, model=GainModel.FULL)])[0],
             "needs rotations about x, y and z")
