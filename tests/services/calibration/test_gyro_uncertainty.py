"""What enters the gyro gain's standard deviation: the sampling period's uncertainty, and the noise of
the stationary means when their sample counts are known (the sizes are checked by test_montecarlo.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.records import FitFailure, SensorCalibration
from shared.sensor_model import GainModel
from tests.services.calibration.test_gyro import T, rotation

K = np.array([[0.0076, 0.0001, -0.00005], [0.00008, 0.0078, 0.0002], [0.0, -0.0001, 0.0075]])


def _fit(*, model: GainModel = GainModel.DIAGONAL, **fields: Any) -> SensorCalibration | FitFailure:
    rng = np.random.default_rng(7)
    raws = {a: rotation(rng, K, a, 180.0, np.array([30.0, -12.0, 5.0]), np.zeros(3), noise=2.0) for a in range(3)}
    rotations = {a: GyroRotation(r, 180.0, T, **fields) for a, r in raws.items()}
    return GyroFitter().fit([GyroJob(rotations, model=model)])[0]


@pytest.mark.parametrize("model", [GainModel.DIAGONAL, GainModel.FULL])
def test_a_known_period_uncertainty_alone_gives_the_relative_gain_sd(model: GainModel) -> None:
    # Without sample noise, k = r / S with S proportional to T: sd(k) / |k| = sd(T) / T for every entry.
    rel = 1e-4
    res = _fit(model=model, noise_sd=np.zeros(3), period_sd_s=rel * T, still_counts=(512, 512))
    assert isinstance(res, SensorCalibration)
    gain, std = np.array(res.gain, dtype=float), np.array(res.quality.gain_std, dtype=float)
    np.testing.assert_allclose(std, np.abs(gain) * rel, rtol=1e-9)


def test_the_stationary_means_noise_counts_when_their_sample_counts_are_given() -> None:
    noise = np.full(3, 2.0)
    given, unknown = _fit(noise_sd=noise, still_counts=(512, 512)), _fit(noise_sd=noise)
    assert isinstance(given, SensorCalibration) and isinstance(unknown, SensorCalibration)
    assert "not known" not in given.quality.note
    assert "leaves out the noise of the stationary means of rotation(s) x, y, z" in unknown.quality.note
    # 500 rotation samples, means of 512: var 498 + (498/2)^2 (2/512) against 498 alone
    ratio = np.array(given.quality.gain_std, dtype=float) / np.array(unknown.quality.gain_std, dtype=float)
    np.testing.assert_allclose(ratio, np.sqrt(1 + 498 / 4 * 2 / 512), rtol=1e-9)


@pytest.mark.parametrize(("fields", "words"), [
    ({"period_sd_s": -1e-6}, "period uncertainty"),
    ({"period_sd_s": float("nan")}, "period uncertainty"),
    ({"still_counts": (0, 512)}, "still sample counts"),
])
def test_impossible_uncertainty_inputs_are_refused(fields: dict[str, Any], words: str) -> None:
    res = _fit(**fields)
    assert isinstance(res, FitFailure)
    assert words in res.reason and "expected" in res.reason
