from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation, interpolated_bias
from shared.records import SensorCalibration
from shared.sensor_model import GainModel

T = 1 / 256


def rotation(rng: np.random.Generator, K: np.ndarray, axis: int, angle_deg: float, bias0: np.ndarray,
             drift: np.ndarray, noise: float = 0.0, n: int = 500) -> np.ndarray:
    """Raw rate samples of a rotation about ``axis`` (an over-damped profile), stationary means at the ends.

    ``K`` maps raw counts to deg/s; the bias drifts linearly from ``bias0`` by ``drift`` (raw counts).
    """
    t = np.arange(n) / (n - 1)
    profile = np.sin(np.pi * t) ** 2
    rate = np.zeros((n, 3))
    rate[:, axis] = profile * angle_deg / (profile.sum() * T)  # integrates exactly to angle_deg
    bias = bias0 + np.outer(t, drift)
    raw = np.linalg.solve(K, rate.T).T + bias + rng.normal(scale=noise, size=rate.shape)
    raw[0] = bias0
    raw[-1] = bias0 + drift
    return raw


def test_eq7_with_drifting_bias_matches_the_closed_form(rng: np.random.Generator) -> None:
    K = np.diag([0.0076, 0.0078, 0.0075])  # deg/s per count: a 16-bit +-250 deg/s part
    raws = {a: rotation(rng, K, a, 180.0, np.array([30.0, -12.0, 5.0]), np.array([4.0, -3.0, 2.0]), 2.0)
            for a in range(3)}
    res = GyroFitter().fit([GyroJob({a: GyroRotation(r, 180.0, T) for a, r in raws.items()})])[0]
    assert isinstance(res, SensorCalibration)
    for a, raw in raws.items():
        ubar = interpolated_bias(raw)
        closed = 180.0 / (T * (raw[:, a] - ubar[:, a]).sum())
        assert res.gain[a] == pytest.approx(closed, rel=1e-10)
        assert res.gain[a] == pytest.approx(K[a, a], rel=3 * res.quality.gain_std[a] / K[a, a] + 1e-6)
    assert res.quality.max_abs_residual < 1e-8  # the final integrated angle equals r
    assert res.quality.iterations <= 2


def test_single_axis_gives_only_that_gain(rng: np.random.Generator) -> None:
    K = np.diag([0.01, 0.01, 0.01])
    raw = rotation(rng, K, 2, -180.0, np.zeros(3), np.zeros(3))
    res = GyroFitter().fit([GyroJob({2: GyroRotation(raw, -180.0, T)})])[0]
    assert isinstance(res, SensorCalibration)
    assert res.gain[0] is None and res.gain[1] is None
    assert res.gain[2] == pytest.approx(0.01, rel=1e-9)


def test_wrong_rotation_sign_gives_a_negative_gain_that_fails(rng: np.random.Generator) -> None:
    K = np.diag([0.01, 0.01, 0.01])
    raw = rotation(rng, K, 0, 180.0, np.zeros(3), np.zeros(3))
    res = GyroFitter().fit([GyroJob({0: GyroRotation(raw, -180.0, T)})])[0]
    assert isinstance(res, SensorCalibration)
    assert res.verdict.value == "FAIL"
    assert [c.name for c in res.checks if not c.passed] == ["gain_x"]


def test_full_model_recovers_cross_axis_sensitivity(rng: np.random.Generator) -> None:
    K = np.array([[0.0076, 0.0001, -0.00005], [0.00008, 0.0078, 0.0002], [0.0, -0.0001, 0.0075]])
    raws = {a: rotation(rng, K, a, 180.0, np.zeros(3), np.zeros(3), noise=0.5) for a in range(3)}
    job = GyroJob({a: GyroRotation(r, 180.0, T) for a, r in raws.items()}, model=GainModel.FULL)
    res = GyroFitter().fit([job])[0]
    assert isinstance(res, SensorCalibration)
    np.testing.assert_allclose(np.array(res.gain), K, atol=5e-6)
    std = np.array(res.quality.gain_std)
    assert std.shape == (3, 3) and np.all(std > 0)


@settings(max_examples=20, deadline=None)
@given(k=st.floats(1e-3, 0.1), angle=st.sampled_from([-360.0, -180.0, 90.0, 180.0, 360.0]),
       drift=st.floats(-0.03, 0.03), axis=st.integers(0, 2), seed=st.integers(0, 2**31))
def test_property_gain_recovered(k: float, angle: float, drift: float, axis: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    d = np.zeros(3)
    # a drift up to 3 % of the peak rate (in counts): more is refused as "not stationary means", rightly
    d[axis] = drift * 2 * abs(angle) / (k * 500 * T)
    raw = rotation(rng, np.diag([k, k, k]), axis, angle, rng.normal(scale=100, size=3), d)
    res = GyroFitter().fit([GyroJob({axis: GyroRotation(raw, angle, T)})])[0]
    assert isinstance(res, SensorCalibration)
    assert res.gain[axis] == pytest.approx(k, rel=1e-8)
