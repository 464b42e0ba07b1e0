from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.calibration.field import FieldFitter, FieldJob
from shared.records import FitFailure, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind, calibrate
from tests.services.calibration.conftest import static_raw

# One fitter for the module: its solvers are built once, as in the service.
FITTER = FieldFitter()


def _ok(result: SensorCalibration | FitFailure) -> SensorCalibration:
    assert isinstance(result, SensorCalibration), getattr(result, "reason", "")
    return result


def test_recovers_diagonal_gain_and_bias_on_the_report_grid(rng: np.random.Generator) -> None:
    K = np.diag([6.1e-4, 5.9e-4, 6.05e-4])  # m/s^2 per count, a 16-bit +-2 g part
    b = np.array([0.12, -0.3, 0.05])
    raw = static_raw(rng, K, b, 9.8, noise_counts=1.0)
    res = _ok(FITTER.fit([FieldJob(SensorKind.ACCEL, raw)])[0])
    gain = np.array(res.gain, dtype=float)
    std = np.array(res.quality.gain_std)
    assert np.all(np.abs(gain - np.diag(K)) < 4 * std + 1e-12)
    assert np.all(np.abs(np.array(res.bias) - b) < 4 * np.array(res.quality.bias_std))
    assert res.quality.n_samples == 45
    assert res.verdict is Verdict.PASS
    # eq. 5 holds for the calibrated poses up to the noise
    c = calibrate(raw, gain, res.bias)
    assert np.max(np.abs(np.linalg.norm(c, axis=1) - 9.8)) == pytest.approx(res.quality.max_abs_residual)


def test_bias_raw_is_the_offset_in_counts(rng: np.random.Generator) -> None:
    K = np.diag([1e-3, 2e-3, 1.5e-3])
    b = np.array([0.2, -0.1, 0.3])
    res = _ok(FITTER.fit([FieldJob(SensorKind.MAG, static_raw(rng, K, b, 1.0, n=60, noise_counts=0.5))])[0])
    np.testing.assert_allclose(np.array(res.gain) * np.array(res.bias_raw), res.bias, rtol=1e-12)
    np.testing.assert_allclose(res.bias_raw, np.linalg.solve(K, b), atol=2.0)


def test_full_model_recovers_cross_axis_terms(rng: np.random.Generator) -> None:
    K = np.array([[1.0, 0.02, -0.01], [0.02, 0.97, 0.03], [-0.01, 0.03, 1.04]]) * 1e-3
    b = np.array([0.1, 0.2, -0.15])
    raw = static_raw(rng, K, b, 1.0, n=300, noise_counts=0.2)
    res = _ok(FITTER.fit([FieldJob(SensorKind.MAG, raw, model=GainModel.FULL)])[0])
    np.testing.assert_allclose(np.array(res.gain), K, atol=4 * float(np.max(res.quality.gain_std)) + 1e-9)
    assert np.array(res.quality.gain_std).shape == (3, 3)
    diag = _ok(FITTER.fit([FieldJob(SensorKind.MAG, raw)])[0])
    assert diag.quality.rms > 5 * res.quality.rms  # the diagonal model cannot explain cross-axis terms


def test_batch_gives_each_unit_its_own_answer(rng: np.random.Generator) -> None:
    truths, jobs = [], []
    for _ in range(37):
        K = np.diag(rng.uniform(5e-4, 7e-4, 3))
        b = rng.normal(scale=0.3, size=3)
        truths.append((K, b))
        jobs.append(FieldJob(SensorKind.ACCEL, static_raw(rng, K, b, 9.8, noise_counts=1.0)))
    jobs.insert(5, FieldJob(SensorKind.ACCEL, np.full((45, 3), np.nan)))  # one bad unit in the batch
    results = FITTER.fit(jobs)
    assert isinstance(results[5], FitFailure)
    good = results[:5] + results[6:]
    for (K, _), res in zip(truths, good, strict=True):
        assert np.allclose(_ok(res).gain, np.diag(K), rtol=2e-3)


def test_batched_matches_one_by_one(rng: np.random.Generator) -> None:
    jobs = [FieldJob(SensorKind.ACCEL, static_raw(rng, np.diag(rng.uniform(5e-4, 7e-4, 3)),
                                                  rng.normal(scale=0.3, size=3), 9.8)) for _ in range(9)]
    batch = [_ok(r) for r in FITTER.fit(jobs)]
    for job, res in zip(jobs, batch, strict=True):
        alone = _ok(FITTER.fit([job])[0])
        np.testing.assert_allclose(res.gain, alone.gain, rtol=1e-8)
        np.testing.assert_allclose(res.bias, alone.bias, rtol=1e-8, atol=1e-12)


def test_out_of_limits_is_a_fail_result_not_an_exception(rng: np.random.Generator) -> None:
    from shared.limits import Limits, SensorLimits, Window

    limits = Limits(accel=SensorLimits(gain=Window(low=6.5e-4, high=7e-4)))
    raw = static_raw(rng, np.diag([6e-4, 6e-4, 6e-4]), np.zeros(3), 9.8)
    res = _ok(FieldFitter(limits).fit([FieldJob(SensorKind.ACCEL, raw)])[0])
    assert res.verdict is Verdict.FAIL
    assert {c.name for c in res.checks if not c.passed} == {"gain_x", "gain_y", "gain_z"}


def test_given_initial_guess_is_used(rng: np.random.Generator) -> None:
    K = np.diag([6e-4, 6.2e-4, 5.8e-4])
    raw = static_raw(rng, K, np.zeros(3), 9.8)
    guess = (np.diag(K) * 1.05, np.array([0.1, 0.1, 0.1]))
    res = _ok(FITTER.fit([FieldJob(SensorKind.ACCEL, raw, initial=guess)])[0])
    default = _ok(FITTER.fit([FieldJob(SensorKind.ACCEL, raw)])[0])
    np.testing.assert_allclose(res.gain, default.gain, rtol=1e-7)


@settings(max_examples=25, deadline=None)
@given(
    scale=st.floats(1e-4, 1e-2),
    # one sensor's axes share an ADC: their gains differ by tens of percent, not by orders of magnitude
    factors=st.lists(st.floats(0.6, 1.6), min_size=3, max_size=3),
    bias_frac=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    noise_frac=st.floats(0.0, 1e-3),
    seed=st.integers(0, 2**31),
)
def test_property_recovers_random_units(scale: float, factors: list[float], bias_frac: list[float],
                                        noise_frac: float, seed: int) -> None:
    """Over random gains, biases (up to half the field) and noise, the fit recovers the unit."""
    rng = np.random.default_rng(seed)
    gains = [scale * f for f in factors]
    K = np.diag(gains)
    m = 9.8
    b = m * np.array(bias_frac)
    raw = static_raw(rng, K, b, m, n=80, noise_counts=0.0)
    raw += rng.normal(size=raw.shape) * noise_frac * m / np.array(gains)
    res = _ok(FITTER.fit([FieldJob(SensorKind.ACCEL, raw, field=m)])[0])
    tol = 5e-7 + 20 * noise_frac
    np.testing.assert_allclose(res.gain, gains, rtol=tol)
    np.testing.assert_allclose(res.bias, b, atol=tol * m * 4)
    assert res.quality.rms <= 3 * noise_frac * m + 1e-9
