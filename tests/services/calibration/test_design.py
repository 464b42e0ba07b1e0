"""The predicted sd of a routine (services/calibration/design.py, through ``routine_prediction``, what
``linecal routine check`` prints) against the spread of the real batched fits on synthetic data of that
routine: within 10 % for every gain and bias of the accelerometer, magnetometer and gyroscope, for both
shipped routines (deploy/routine.toml, deploy/routine-fast.toml) and a synthetic one that mixes every
kind of step.

The data are made here from the routine's poses with this file's own rotation matrices, not the
prediction's kinematics: static means of ``N_i`` samples of white noise of the simulated units'
``SensorNoise`` (``N_i`` from each pose's dwell, unequal on purpose in the mixed routine and the fast
one so the unweighted fit's sandwich covariance matters), and gyro rotations of the plan's rotation
samples with still windows of the step's ``still_s`` (their means and spread drawn from their exact
distributions, ``montecarlo.still_windows``), a linear bias drift across them.

With ``n`` fits an empirical sd has a relative sampling sd of about ``1 / sqrt(2 n)``: 1500 fits give
1.8 %, so the 10 % tolerance is 5.5 of those and the ~20 ratios of a routine do not fail by chance
(the largest stays within about 5 % of 1 whatever the seed), while a prediction off by 2x, or by
1.25x, fails (``test_a_wrong_prediction_fails``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from linecal.routine_check import routine_prediction
from services.calibration.design import Nominal
from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.records import SensorCalibration
from shared.sensor_model import FloatArray, GainModel, SensorKind
from stations.gimbal import GimbalConfig
from stations.routine import GridStep, PosesStep, RotationStep, Routine, SensorNoise, load_routine, plan_routine
from tests.conftest import SharedFits
from tests.services.calibration.conftest import field_solver_group
from tests.services.calibration.montecarlo import still_windows

#: Hundreds of fits per shipped routine: in `make test-statistics`, not in `make test` or the quick tier.
pytestmark = pytest.mark.statistics

FITS = 1500
SEED = 20260613
NOISE = SensorNoise()
GIMBAL = GimbalConfig()
DEPLOY = Path(__file__).resolve().parents[3] / "deploy"
#: Within this of the empirical sd (what the prediction promises: 10 %).
TOLERANCE = 0.10


def routine() -> Routine:
    """Grid poses of 1 s, a few explicit poses of 0.25 s (pan turned too), and three rotations, the x one's
    still windows also static poses of eq. 6."""
    return Routine(name="mixed", steps=[
        GridStep(roll_deg=[-135.0, -45.0, 45.0, 135.0, 180.0], tilt_deg=[-90.0, -45.0, 0.0, 45.0, 90.0], dwell_s=1.0),
        PosesStep(poses_deg=[[90.0, 30.0, 20.0], [-60.0, -120.0, 60.0], [30.0, 170.0, -30.0], [120.0, 60.0, -70.0]],
                  dwell_s=0.25),
        RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=1.5, still_as_static=True),
        RotationStep(axis="y", gimbal_axis="tilt", start_deg=-90, end_deg=90, still_s=0.75),
        RotationStep(axis="z", gimbal_axis="pan", start_deg=-90, end_deg=90, still_s=2.0, speed=12),
    ])


def _R(axis: int, deg: float) -> FloatArray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]  # right-handed about x, y, z
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _static(r: Routine) -> tuple[list[tuple[float, float, float]], list[float]]:
    """The routine's static poses (pan, roll, tilt) and their seconds, read from the steps themselves."""
    poses: list[tuple[float, float, float]] = []
    seconds: list[float] = []
    for step in r.steps:
        if isinstance(step, GridStep):
            for p in step.poses():
                poses.append((p.pan_deg, p.roll_deg, p.tilt_deg))
                seconds.append(step.dwell_s)
        elif isinstance(step, PosesStep):
            poses.extend((a, b, c) for a, b, c in step.poses_deg)
            seconds.extend([step.dwell_s] * len(step.poses_deg))
        elif step.still_as_static:
            for q in (step.start_pose(), step.end_pose()):
                poses.append((q.pan_deg, q.roll_deg, q.tilt_deg))
                seconds.append(step.still_s)
    return poses, seconds


def _field_fits(fitter: FieldFitter, rng: np.random.Generator, kind: SensorKind, r: Routine, K: FloatArray,
                b: FloatArray, world: FloatArray, m: float, noise: float) -> tuple[FloatArray, FloatArray]:
    """Estimates (FITS, 6): gains then biases, of the real batched fit of synthetic datasets."""
    poses, seconds = _static(r)
    d = np.array([(_R(2, pan) @ _R(0, roll) @ _R(1, tilt)).T @ world for pan, roll, tilt in poses])
    c = m * d  # what a perfect sensor reads, output units
    n = np.round(np.array(seconds) * NOISE.rate_hz)
    # the mean of n samples of white noise (output units), then eq. 1 inverted to raw counts
    noisy = c[None] + rng.normal(size=(FITS, *c.shape)) * (noise / np.sqrt(n))[None, :, None]
    raw = np.linalg.solve(K, (noisy + b).transpose(0, 2, 1)).transpose(0, 2, 1)
    results = fitter.fit([FieldJob(kind, u, field=m) for u in raw])
    est = []
    for res in results:
        assert isinstance(res, SensorCalibration), getattr(res, "reason", res)
        est.append([*res.gain, *res.bias])
    return np.array(est, dtype=float), np.r_[np.diag(K), b]


ACCEL_K, ACCEL_B = np.diag([1.02, 0.98, 1.01]) * 9.81 / 16384, np.array([0.25, -0.18, 0.31])
MAG_K, MAG_B = np.diag([1.02, 0.98, 1.01]) / 534, np.array([0.3, -0.2, 0.15])
GYRO_K = np.diag([1.012, 0.991, 1.004]) / 65.5


def _diag(K: FloatArray) -> tuple[float, float, float]:
    return float(K[0, 0]), float(K[1, 1]), float(K[2, 2])


def shipped(name: str) -> Routine:
    return load_routine(DEPLOY / name)


#: The routines compared: a synthetic one with every kind of step, the report's and the fast one.
ROUTINES = {"mixed": routine, "report": lambda: shipped("routine.toml"), "fast": lambda: shipped("routine-fast.toml")}


def _report(r: Routine) -> dict[str, object]:
    """The prediction for the simulated units' noise at the synthetic unit's gains and biases (the
    magnetometer's hard iron of 0.3 field units moves its bias sd by some 15 % against b = 0)."""
    unit = Nominal(accel=_diag(ACCEL_K), mag=_diag(MAG_K), gyro=_diag(GYRO_K), accel_bias=tuple(ACCEL_B),
                   mag_bias=tuple(MAG_B))
    return routine_prediction(r, GIMBAL, NOISE, None, None, 1, nominal=unit)


def _field_spread(fitter: FieldFitter, rng: np.random.Generator, kind: SensorKind,
                  r: Routine) -> tuple[FloatArray, FloatArray]:
    """The empirical sd of the relative gains and of the biases (output units) of the field fits."""
    if kind is SensorKind.ACCEL:
        K, b = ACCEL_K, ACCEL_B
        world, m, noise = np.array([0.0, 0.0, 1.0]), 9.81, NOISE.accel_mps2
    else:
        K, b = MAG_K, MAG_B
        inc = np.radians(70.0)
        world, m, noise = np.array([np.cos(inc), 0.0, -np.sin(inc)]), 1.0, NOISE.mag
    est, true = _field_fits(fitter, rng, kind, r, K, b, world, m, noise)
    spread = est.std(axis=0, ddof=1)
    return spread[:3] / true[:3], spread[3:]


def _gyro_spread(fitter: GyroFitter, rng: np.random.Generator, r: Routine) -> tuple[FloatArray, FloatArray]:
    """The empirical sd of the relative gyro gains and of the gyro biases (deg/s) of eq. 7-8's fits."""
    plan = plan_routine(r, GIMBAL)
    K = GYRO_K
    bias0 = np.array([30.0, -12.0, 5.0])  # raw counts
    drift = np.array([4.0, -3.0, 2.0])  # raw counts across each rotation
    noise = NOISE.gyro_dps * 65.5  # raw counts, about the truth's gains
    T = 1 / NOISE.rate_hz
    units: list[dict[int, GyroRotation]] = [{} for _ in range(FITS)]
    for planned in plan.rotations:
        step = planned.step
        axis = "xyz".index(step.axis)
        n = round(planned.move_s * NOISE.rate_hz)
        still = round(step.still_s * NOISE.rate_hz)
        t = np.arange(1, n + 1)
        profile = np.sin(np.pi * t / (n + 1)) ** 2
        rate = np.zeros((n, 3))
        rate[:, axis] = profile * 180.0 / (T * profile.sum())
        moving = np.linalg.solve(K, rate.T).T + bias0 + np.outer(t / (n + 1), drift)
        mean_b, mean_a, sd = still_windows(rng, bias0, bias0 + drift, noise, still, FITS)
        during = moving + rng.normal(scale=noise, size=(FITS, n, 3))
        raw = np.concatenate([mean_b[:, None], during, mean_a[:, None]], axis=1)
        for j in range(FITS):
            units[j][axis] = GyroRotation(raw[j], 180.0, T, sd[j], still_counts=(still, still))
    est_k, est_b = [], []
    for res in fitter.fit([GyroJob(u) for u in units]):
        assert isinstance(res, SensorCalibration), getattr(res, "reason", res)
        est_k.append(res.gain)
        est_b.append(res.bias)
    k, bias = np.array(est_k, dtype=float), np.array(est_b, dtype=float)
    return k.std(axis=0, ddof=1) / np.diag(K), bias.std(axis=0, ddof=1)


@dataclass(frozen=True)
class Comparison:
    """Per parameter group ("accel gain", ...): the predicted sd and the Monte-Carlo sd of the fits
    (gains relative, biases in output units)."""

    routine: str
    predicted: dict[str, FloatArray]
    empirical: dict[str, FloatArray]


def _param(name: str) -> object:
    """A routine; those with as many static poses (to the solver's bucket) fit on one solver (one worker)."""
    return pytest.param(name, id=name, marks=field_solver_group(GainModel.DIAGONAL, len(_static(ROUTINES[name]())[0])))


@pytest.fixture(scope="module", params=[_param(name) for name in ROUTINES])
def comparison(request: pytest.FixtureRequest, shared_fits: SharedFits) -> Comparison:
    """The routine's comparison, fitted on the session's solvers (one fit at a time, as they ask)."""
    name: str = request.param
    r = ROUTINES[name]()
    report = _report(r)
    rel: dict[str, list[float]] = report["predicted_sd_rel"]  # type: ignore[assignment]
    sd: dict[str, dict[str, list[float]]] = report["predicted_sd"]  # type: ignore[assignment]
    predicted: dict[str, FloatArray] = {}
    empirical: dict[str, FloatArray] = {}
    with shared_fits.lock:
        for i, kind in enumerate((SensorKind.ACCEL, SensorKind.MAG)):
            rng = np.random.default_rng([SEED, i + 1])
            spread = _field_spread(shared_fits.field, rng, kind, r)
            empirical[f"{kind.value} gain"], empirical[f"{kind.value} bias"] = spread
        spread = _gyro_spread(shared_fits.gyro, np.random.default_rng([SEED, 3]), r)
        empirical["gyro gain"], empirical["gyro bias"] = spread
    for sensor in ("accel", "mag", "gyro"):
        predicted[f"{sensor} gain"] = np.asarray(rel[sensor], dtype=float)
        predicted[f"{sensor} bias"] = np.asarray(sd[sensor]["bias"], dtype=float)
    return Comparison(name, predicted, empirical)


def _assert_close(what: str, predicted: FloatArray, empirical: FloatArray) -> None:
    ratio = np.asarray(predicted) / empirical
    assert np.all(np.abs(ratio - 1) <= TOLERANCE), f"{what}: predicted / Monte-Carlo sd {ratio.round(3).tolist()}"


@pytest.mark.parametrize("group", ["accel gain", "accel bias", "mag gain", "mag bias", "gyro gain", "gyro bias"])
def test_predicted_sd_matches_the_spread_of_the_fits(comparison: Comparison, group: str) -> None:
    _assert_close(f"{comparison.routine}: {group}", comparison.predicted[group], comparison.empirical[group])


@pytest.mark.parametrize("factor", [2.0, 0.5, 1.25, 0.8])
def test_a_wrong_prediction_fails(comparison: Comparison, factor: float) -> None:
    """The check can fail: every group's prediction scaled by ``factor`` is caught, and so is one axis's."""
    for group, predicted in comparison.predicted.items():
        with pytest.raises(AssertionError, match="predicted / Monte-Carlo sd"):
            _assert_close(group, predicted * factor, comparison.empirical[group])
        for a in range(3):
            wrong = predicted.copy()
            wrong[a] *= factor
            with pytest.raises(AssertionError):
                _assert_close(f"{group} {'xyz'[a]}", wrong, comparison.empirical[group])


def test_the_shipped_routines_are_all_compared() -> None:
    """Both shipped routines are among those compared, with enough static poses for eq. 6's sd."""
    for name, file in (("report", "routine.toml"), ("fast", "routine-fast.toml")):
        r = ROUTINES[name]()
        assert r == shipped(file)
        assert len(_static(r)[0]) > 6, f"{name}: {len(_static(r)[0])} static poses"
