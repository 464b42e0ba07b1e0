"""A given initial guess (``FieldJob.initial``) is where the solver starts."""

from __future__ import annotations

import numpy as np

from services.calibration.field import FieldFitter, FieldJob
from shared.records import SensorCalibration
from shared.sensor_model import GainModel, SensorKind
from tests.services.calibration.conftest import static_raw


def test_a_negated_guess_converges_to_the_mirrored_solution(rng: np.random.Generator) -> None:
    # |K u - b| = |(-K) u - (-b)|: the mirror fits the magnitudes as well, and only a start on its side
    # reaches it; the closed-form start always gives positive gains.
    K, b = np.diag([6e-4, 6.2e-4, 5.8e-4]), np.array([0.12, -0.3, 0.05])
    raw = static_raw(rng, K, b, 9.8)
    fitter = FieldFitter()
    default = fitter.fit([FieldJob(SensorKind.ACCEL, raw)])[0]
    mirrored = fitter.fit([FieldJob(SensorKind.ACCEL, raw, initial=(-np.diag(K) * 1.02, -b * 0.9))])[0]
    assert isinstance(default, SensorCalibration) and isinstance(mirrored, SensorCalibration)
    assert np.all(np.array(default.gain) > 0)
    np.testing.assert_allclose(np.array(mirrored.gain, dtype=float), -np.array(default.gain, dtype=float), rtol=1e-7)
    np.testing.assert_allclose(np.array(mirrored.bias, dtype=float), -np.array(default.bias, dtype=float),
                               rtol=1e-6, atol=1e-9)
    assert np.isclose(mirrored.quality.rms, default.quality.rms, rtol=1e-9)


def test_a_full_model_guess_is_used_in_a_batch(rng: np.random.Generator) -> None:
    K = np.array([[1.0, 0.02, -0.01], [0.02, 0.97, 0.03], [-0.01, 0.03, 1.04]]) * 1e-3
    b = np.array([0.1, 0.2, -0.15])
    raw = static_raw(rng, K, b, 1.0, n=60, noise_counts=0.2)
    jobs = [FieldJob(SensorKind.MAG, raw, model=GainModel.FULL),
            FieldJob(SensorKind.MAG, raw, model=GainModel.FULL, initial=(-K, -b))]
    default, mirrored = FieldFitter().fit(jobs)
    assert isinstance(default, SensorCalibration) and isinstance(mirrored, SensorCalibration)
    np.testing.assert_allclose(np.array(mirrored.gain, dtype=float), -np.array(default.gain, dtype=float),
                               rtol=1e-6, atol=1e-12)
