"""Every term of the uncertainty budget is the size its source really moves the parameters by.

Each test perturbs one input by the standard uncertainty the budget assigns it (or draws it many times)
and runs the real fitter again: the parameters must move by the term's stated size. A term 2x too big or
too small fails here, whatever the other terms do; the honesty tests (against the realistic simulator)
then check that together they cover the truth as often as they claim.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.calibration.field import FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from services.calibration.gyro_budget import bias_curvature
from services.calibration.turn import FieldCalibration, measure_turn
from shared.records import SensorCalibration
from shared.sensor_model import FloatArray, GainModel, SensorKind
from tests.conftest import SharedFits
from tests.services.calibration.conftest import field_solver_group, grid_directions
from tests.services.calibration.test_gyro import T, rotation

K_ACCEL = np.array([[6.0e-4, 1.2e-6, -0.8e-6], [1.2e-6, 6.1e-4, 0.5e-6], [-0.8e-6, 0.5e-6, 5.9e-4]])
B_ACCEL = np.array([0.2, -0.15, 0.3])
NOISE_COUNTS = 55.0  # the simulated accelerometer's: 0.033 m/s^2 at 6e-4 m/s^2 per count
SAMPLES = 256
K_GYRO = np.diag([0.0152, 0.0155, 0.0150])


def _term(cal: SensorCalibration, name: str) -> tuple[FloatArray, FloatArray]:
    (t,) = [t for t in cal.quality.uncertainty_budget if t.name == name]
    return np.asarray(t.gain, dtype=float), np.asarray(t.bias, dtype=float)


def _means(rng: np.random.Generator | None, n: int = SAMPLES) -> FloatArray:
    u = np.linalg.solve(K_ACCEL, (9.81 * grid_directions() + B_ACCEL).T).T
    if rng is not None:
        u = u + rng.normal(scale=NOISE_COUNTS / np.sqrt(n), size=u.shape)
    return np.asarray(u, dtype=float)


#: The tests that fit hundreds of full-model units on the session's solvers share a worker with the
#: Monte-Carlo cases that use that solver (its stacked batch of 8 units takes seconds to build).
FULL_SOLVER = field_solver_group(GainModel.FULL, len(grid_directions()))


def _accel(fits: SharedFits, raw: FloatArray, **fields: Any) -> SensorCalibration:
    job = FieldJob(SensorKind.ACCEL, raw, field=fields.pop("field", 9.81), model=GainModel.FULL,
                   pose_sd=np.full(raw.shape, NOISE_COUNTS), pose_n=np.full(len(raw), SAMPLES), **fields)
    with fits.lock:
        (cal,) = fits.field.fit([job])
    assert isinstance(cal, SensorCalibration), cal
    return cal


def test_the_field_term_is_the_gain_change_of_m_moved_by_its_uncertainty(shared_fits: SharedFits) -> None:
    raw = _means(None)
    base = _accel(shared_fits, raw, field_sd=0.003)
    moved = _accel(shared_fits, raw, field=9.81 + 0.003)
    dK = np.abs(np.array(moved.gain) - np.array(base.gain))
    db = np.abs(np.array(moved.bias) - np.array(base.bias))
    gain, bias = _term(base, "field")
    np.testing.assert_allclose(gain, dK, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(bias, db, rtol=1e-3, atol=1e-9)


@FULL_SOLVER
def test_the_noise_term_is_the_spread_of_the_fits_of_noisy_means(shared_fits: SharedFits) -> None:
    rng = np.random.default_rng(11)
    jobs = [FieldJob(SensorKind.ACCEL, raw, field=9.81, model=GainModel.FULL, pose_sd=np.full(raw.shape, NOISE_COUNTS),
                     pose_n=np.full(len(raw), SAMPLES)) for raw in (_means(rng) for _ in range(400))]
    with shared_fits.lock:  # the session's solvers: a batch this size is slow to build
        fits = [f for f in shared_fits.field.fit(jobs) if isinstance(f, SensorCalibration)]
    assert len(fits) == 400
    diag = np.array([np.diag(np.array(f.gain)) for f in fits])
    bias = np.array([f.bias for f in fits])
    stated_gain, stated_bias = _term(fits[0], "noise")
    # 400 fits: an empirical sd is good to about 3.5 %, so 10 % separates right from 2x (or 1.25x) wrong
    np.testing.assert_allclose(diag.std(axis=0, ddof=1), np.diag(stated_gain), rtol=0.10)
    np.testing.assert_allclose(bias.std(axis=0, ddof=1), stated_bias, rtol=0.10)


def test_misfit_shows_only_where_the_residuals_exceed_the_noise(shared_fits: SharedFits) -> None:
    rng = np.random.default_rng(12)
    raw = _means(rng)
    assert not np.any(_term(_accel(shared_fits, raw), "misfit")[0])
    disturbed = raw.copy()
    disturbed[::3] *= 1.002  # a field 0.2 % stronger at a third of the poses: the model cannot follow it
    gain, _ = _term(_accel(shared_fits, disturbed), "misfit")
    assert np.all(np.diag(gain) > np.diag(_term(_accel(shared_fits, disturbed), "noise")[0]))


@FULL_SOLVER
def test_the_quantisation_term_covers_the_rounding_a_quiet_sensor_keeps(shared_fits: SharedFits) -> None:
    # noise far under a count: the means are whole counts and their rounding is not averaged away
    rng = np.random.default_rng(13)
    # a random sub-count offset per unit, part of its true bias; 48 whole batches of the solver's 8
    shifts = rng.uniform(-0.5, 0.5, size=(384, 3))
    jobs = [FieldJob(SensorKind.ACCEL, np.round(_means(None) + shift), field=9.81, model=GainModel.FULL,
                     pose_sd=np.full((45, 3), 0.1), pose_n=np.full(45, SAMPLES)) for shift in shifts]
    errors, stated = [], []
    with shared_fits.lock:
        cals = shared_fits.field.fit(jobs)
    for cal, shift in zip(cals, shifts, strict=True):
        assert isinstance(cal, SensorCalibration)
        errors.append(np.array(cal.bias) - (B_ACCEL + K_ACCEL @ shift))
        stated.append(_term(cal, "quantisation")[1])
    ratio = np.std(np.array(errors), axis=0) / np.mean(np.array(stated), axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.3)), ratio


def _rotations(rng: np.random.Generator, **fields: Any) -> dict[int, GyroRotation]:
    raws = {a: rotation(rng, K_GYRO, a, 180.0, np.array([30.0, -12.0, 5.0]), np.zeros(3), noise=7.0)
            for a in range(3)}
    base: dict[str, Any] = {"noise_sd": np.full(3, 7.0), "still_counts": (512, 512)}
    return {a: GyroRotation(r, 180.0, T, **(base | fields)) for a, r in raws.items()}


@pytest.mark.parametrize("model", [GainModel.DIAGONAL, GainModel.FULL])
def test_the_angle_term_is_the_gain_change_of_r_moved_by_its_uncertainty(model: GainModel) -> None:
    rots = _rotations(np.random.default_rng(14), angle_sd_deg=0.05)
    (base,) = GyroFitter().fit([GyroJob(rots, model=model)])
    for a in range(3):
        moved = dict(rots)
        moved[a] = GyroRotation(**{**rots[a].__dict__, "angle_deg": 180.05})
        (m,) = GyroFitter().fit([GyroJob(moved, model=model)])
        assert isinstance(base, SensorCalibration) and isinstance(m, SensorCalibration)
        dK = np.abs(np.asarray(m.gain, dtype=float) - np.asarray(base.gain, dtype=float))
        gain, _ = _term(base, "angle")
        if model is GainModel.DIAGONAL:
            assert dK[a] == pytest.approx(gain[a], rel=1e-4)
        else:  # K = D S^-1 with D's column a = r_a e_a: rotation a's angle moves row a of K, and only it
            np.testing.assert_allclose(dK[a], gain[a], rtol=1e-3, atol=1e-13)


def test_the_period_term_is_the_gain_change_of_t_moved_by_its_uncertainty() -> None:
    rots = _rotations(np.random.default_rng(15), period_sd_s=T * 1e-4)
    (base,) = GyroFitter().fit([GyroJob(rots, model=GainModel.FULL)])
    moved = {a: GyroRotation(**{**r.__dict__, "period_s": T * (1 + 1e-4)}) for a, r in rots.items()}
    (m,) = GyroFitter().fit([GyroJob(moved, model=GainModel.FULL)])
    assert isinstance(base, SensorCalibration) and isinstance(m, SensorCalibration)
    dK = np.abs(np.asarray(m.gain, dtype=float) - np.asarray(base.gain, dtype=float))
    np.testing.assert_allclose(_term(base, "period")[0], dK, rtol=1e-3, atol=1e-12)


def test_the_axis_term_is_the_gain_change_of_the_axis_tilted_by_its_uncertainty() -> None:
    sd = np.radians(0.2)
    rots = _rotations(np.random.default_rng(16), axis_sd_rad=sd)
    (base,) = GyroFitter().fit([GyroJob(rots, model=GainModel.FULL)])
    assert isinstance(base, SensorCalibration)
    gain, _ = _term(base, "axis")
    tilted = dict(rots)
    n = np.array([np.cos(sd), np.sin(sd), 0.0])  # the x rotation's axis tilted towards y by one sd
    tilted[0] = GyroRotation(**{**rots[0].__dict__, "axis_vector": n})
    (m,) = GyroFitter().fit([GyroJob(tilted, model=GainModel.FULL)])
    assert isinstance(m, SensorCalibration)
    dK = np.abs(np.asarray(m.gain, dtype=float) - np.asarray(base.gain, dtype=float))
    assert dK[1, 0] == pytest.approx(gain[1, 0], rel=0.02)  # K_yx: the tilt's first-order effect


def test_the_drift_term_is_what_a_curving_bias_leaves_in_the_integral() -> None:
    # the bias follows a parabola over the run: eq. 8's chord through the still windows' means misses it
    gamma = 2.0  # raw counts / s^2
    t = np.linspace(0, 60, 30)
    track = (t, np.outer(0.5 * gamma * t**2, np.ones(3)), np.full((30, 3), 1e-3))
    curvature = bias_curvature(*track)
    assert curvature is not None
    np.testing.assert_allclose(curvature, gamma, rtol=1e-3)
    rots = _rotations(np.random.default_rng(17))
    (base,) = GyroFitter().fit([GyroJob(rots, model=GainModel.DIAGONAL, bias_track=track)])
    assert isinstance(base, SensorCalibration)
    n = len(rots[0].raw) - 2
    W = 512 * T  # each still window, the means of ``_rotations``
    curved = {}
    for a, r in rots.items():
        raw = r.raw.copy()
        s = W + (np.arange(n) + 0.5) * T  # the rotation's samples, from the start of the window before
        raw[1:-1, a] += 0.5 * gamma * s**2
        # each still mean: the parabola averaged over its window
        raw[0, a] += 0.5 * gamma * W**2 / 3
        end = W + n * T
        raw[-1, a] += 0.5 * gamma * ((end + W) ** 3 - end**3) / (3 * W)
        curved[a] = GyroRotation(**{**r.__dict__, "raw": raw})
    (c,) = GyroFitter().fit([GyroJob(curved, model=GainModel.DIAGONAL)])
    assert isinstance(c, SensorCalibration)
    dk = np.abs(np.asarray(c.gain, dtype=float) - np.asarray(base.gain, dtype=float))
    np.testing.assert_allclose(_term(base, "drift")[0], dk, rtol=0.05)


def _circle_rows(rng: np.random.Generator | None, sem: float) -> FloatArray:
    """Accelerometer rows of a unit turned 180 deg about x: gravity turns in its y-z plane (the ends, the
    still means, fix the angle; the rows between only count whole turns and give the plane)."""
    th = np.radians(np.r_[0.0, np.linspace(0, 180, 60), 180.0])
    c = 9.81 * np.column_stack([np.zeros_like(th), np.cos(th), -np.sin(th)])
    u = np.linalg.solve(K_ACCEL, (c + B_ACCEL).T).T
    if rng is not None:
        u[[0, -1]] += rng.normal(scale=sem, size=(2, 3))
    return np.asarray(u, dtype=float)


def test_the_measured_turn_states_the_noise_of_its_still_means() -> None:
    rng = np.random.default_rng(18)
    cal = FieldCalibration(K_ACCEL, B_ACCEL, GainModel.FULL, None)
    sd = NOISE_COUNTS
    angles, stated = [], []
    for _ in range(400):
        got = measure_turn(_circle_rows(rng, sd / np.sqrt(512)), 0, "accel", cal, (512, 512), np.full((2, 3), sd))
        assert not isinstance(got, str)
        angles.append(got.angle_deg)
        stated.append(got.noise_sd_deg)
    assert np.std(angles, ddof=1) == pytest.approx(np.mean(stated), rel=0.10)


@FULL_SOLVER
def test_the_measured_turn_states_the_uncertainty_its_calibration_leaves(shared_fits: SharedFits) -> None:
    # the accelerometer fitted from noisy poses again and again: the turn each fit sees spreads as stated
    rng = np.random.default_rng(19)
    rows = _circle_rows(None, 0.0)
    jobs = [FieldJob(SensorKind.ACCEL, raw, field=9.81, model=GainModel.FULL, pose_sd=np.full(raw.shape, NOISE_COUNTS),
                     pose_n=np.full(len(raw), SAMPLES)) for raw in (_means(rng) for _ in range(240))]
    angles, stated = [], []
    with shared_fits.lock:
        outcomes = shared_fits.field.fit_outcomes(jobs)
    for got in outcomes:
        assert isinstance(got.result, SensorCalibration) and got.direction_cov is not None
        K, b = np.asarray(got.result.gain, dtype=float), np.asarray(got.result.bias, dtype=float)
        turn = measure_turn(rows, 0, "accel", FieldCalibration(K, b, GainModel.FULL, got.direction_cov), (512, 512),
                            np.full((2, 3), 1e-9))
        assert not isinstance(turn, str)
        angles.append(turn.angle_deg)
        stated.append(turn.calibration_sd_deg)
    assert np.std(angles, ddof=1) == pytest.approx(np.mean(stated), rel=0.15)
