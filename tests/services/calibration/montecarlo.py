"""Monte-Carlo check of the reported uncertainties: many noisy datasets of one known unit, fitted as one
batch, then the reported standard deviations against the spread of the estimates, and how often the
95 % interval ``estimate +- 1.96 sd`` holds the true value.

The datasets are made from the true parameters alone, by inverting eq. 1 (``u = K^-1 (c + b)``) for the
values ``c`` a perfect sensor would read, and adding white noise to every raw sample; nothing here calls
the fit's own code (no eq. 8 interpolation, no integral, no closed-form guess).

- Accelerometer and magnetometer: the report's grid, pan 0, roll -180:45:180, tilt -90:45:90 (45
  poses), each pose the mean of 1 s of white-noise samples at 256 Hz (drawn from that mean's exact
  distribution, normal with sd / 16, rather than as 256 samples to average).
- Gyroscope: one 180 deg rotation about each sensor axis, 2 s long, with 2 s still windows before and
  after at 256 Hz; the first and last rows are the windows' means, the noise is the still samples' spread
  as the solver's assembler measures it (both drawn from their exact distributions, ``still_windows``),
  and the bias drifts linearly across the rotation from the first window's level to the second's (eq. 8's
  model). Optionally the sampling period is known only to a relative standard deviation: each unit's
  logged period is off by a draw of it.

Used by ``test_montecarlo.py`` (the assertions) and ``bench/montecarlo.py`` (the table).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.records import SensorCalibration
from shared.sensor_model import FloatArray, GainModel, SensorKind

RATE_HZ = 256
PERIOD_S = 1.0 / RATE_HZ
POSE_SAMPLES = RATE_HZ  # 1 s per pose
STILL_SAMPLES = 2 * RATE_HZ  # 2 s still windows
ROTATION_SAMPLES = 2 * RATE_HZ  # a 180 deg turn in 2 s
ROTATION_DEG = 180.0
#: Two-sided 95 % point of the standard normal distribution.
Z95 = 1.959963984540054

# Near an MPU-9250 (accel +-2 g, gyro +-500 deg/s) and an HMC5883L; white noise per raw sample, counts.
ACCEL_COUNTS_PER_MPS2 = 16384.0 / 9.81
MAG_COUNTS_PER_FIELD = 534.0
GYRO_COUNTS_PER_DPS = 65.5
ACCEL_NOISE_COUNTS = 0.033 * ACCEL_COUNTS_PER_MPS2  # 0.033 m/s^2
MAG_NOISE_COUNTS = 0.006 * MAG_COUNTS_PER_FIELD
GYRO_NOISE_COUNTS = 0.11 * GYRO_COUNTS_PER_DPS  # 0.11 deg/s


@dataclass(frozen=True)
class Case:
    name: str
    sensor: SensorKind
    model: GainModel
    #: Fits in the test suite's run: enough that the right sd passes both checks with a wide margin
    #: whatever the seed, while one 2x off (even 1.25x) fails them by far. The sample sd of n fits is good
    #: to 1 / sqrt(2 n), 1.1 % at 4096 and 1.6 % at 2000, against the sd ratio's 10 %; the coverage pooled
    #: over a kind is good to at most sqrt(0.05 * 0.95 / n), 0.34 % at 4096 (a fit's parameters share one
    #: residual variance), against a window 1.3 points below the ~94.8 % the accelerometer's and
    #: magnetometer's t-widened sd covers (2 points about the gyro's 95 %). Over 13 seeds (20100920 and
    #: 1-12) their ratios stayed within 0.98-1.07 and their coverages within 0.943-0.953, and the gyro's
    #: within 0.96-1.06 and 0.943-0.958 at 2000; an sd 2x too large reads a ratio of 2 and covers 99.99 %,
    #: one 2x too small 0.5 and 68 % (the budget's noise term scaled by 2, 0.5, 1.25 or 0.8 fails every
    #: case). 4096 is 512 whole batches of the solver's 8 units (no smaller batch to build a solver for);
    #: the gyro keeps 2000: at 1000 its lowest coverage over those seeds came within a point of the bound.
    fits: int
    #: Relative standard deviation of the logged sampling period (gyro), also given to the fit.
    period_rel_sd: float = 0.0
    #: Whether the fit is told how many samples the stationary means average (gyro ``still_counts``).
    still_counts_known: bool = True

    @property
    def slug(self) -> str:
        return self.name.replace(", ", "-").replace(" ", "-").replace("+-", "")


CASES = (
    Case("accel diagonal", SensorKind.ACCEL, GainModel.DIAGONAL, 4096),
    Case("accel full", SensorKind.ACCEL, GainModel.FULL, 4096),
    Case("mag diagonal", SensorKind.MAG, GainModel.DIAGONAL, 4096),
    Case("mag full", SensorKind.MAG, GainModel.FULL, 4096),
    Case("gyro diagonal", SensorKind.GYRO, GainModel.DIAGONAL, 2000),
    Case("gyro diagonal, period +-60 ppm", SensorKind.GYRO, GainModel.DIAGONAL, 2000, period_rel_sd=6e-5),
    Case("gyro full", SensorKind.GYRO, GainModel.FULL, 2000),
    Case("gyro full, period +-60 ppm", SensorKind.GYRO, GainModel.FULL, 2000, period_rel_sd=6e-5),
)
#: Seed of the test suite's run (the figures in docs/montecarlo.md use it too).
SEED = 20100920
#: Not asserted: without ``still_counts`` the fit leaves the means' noise out of gain_std (its note says
#: so); the benchmark shows by how much.
UNASSERTED = (
    Case("gyro diagonal, still counts not given", SensorKind.GYRO, GainModel.DIAGONAL, 2000,
         still_counts_known=False),
)


@dataclass(frozen=True)
class Estimates:
    """Every fit's estimates and reported standard deviations, one column per parameter."""

    case: Case
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    truth: FloatArray  # (P,)
    estimate: FloatArray  # (N, P)
    sd: FloatArray  # (N, P)


@dataclass(frozen=True)
class KindFigures:
    """One kind of parameter of one case (e.g. the three diagonal gains)."""

    kind: str
    names: tuple[str, ...]
    #: Per parameter: RMS of the reported sd over the fits divided by the sample sd of the estimates.
    sd_ratio: FloatArray
    #: Share of (fit, parameter) pairs of this kind whose 95 % interval holds the true value.
    coverage: float
    n_fits: int


def truth(case: Case) -> tuple[FloatArray, FloatArray]:
    """The unit's true ``K`` (output units per count) and ``b`` (eq. 1; gyro: raw bias before, drift)."""
    if case.sensor is SensorKind.GYRO:
        rel = np.diag([1.012, 0.991, 1.004])
        if case.model is GainModel.FULL:  # cross-axis sensitivity and misalignment, not symmetric
            rel = rel + np.array([[0.0, 0.006, -0.004], [0.005, 0.0, 0.008], [-0.003, 0.004, 0.0]])
        return rel / GYRO_COUNTS_PER_DPS, np.array([30.0, -12.0, 5.0])
    nominal, b = ((1 / ACCEL_COUNTS_PER_MPS2, np.array([0.25, -0.18, 0.31])) if case.sensor is SensorKind.ACCEL
                  else (1 / MAG_COUNTS_PER_FIELD, np.array([0.3, -0.2, 0.15])))
    rel = np.diag([1.02, 0.98, 1.01])
    if case.model is GainModel.FULL:  # symmetric: cross-axis terms, soft iron
        rel = rel + np.array([[0.0, 0.004, -0.003], [0.004, 0.0, 0.006], [-0.003, 0.006, 0.0]])
    return rel * nominal, b


def grid_poses_deg() -> FloatArray:
    """(pan, roll, tilt) of the report's grid: pan 0, roll -180:45:180, tilt -90:45:90."""
    return np.array([(0.0, roll, tilt) for roll in range(-180, 181, 45) for tilt in range(-90, 91, 45)],
                    dtype=float)


def _rot(axis: int, angle_deg: float) -> FloatArray:
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def body_directions(world: FloatArray) -> FloatArray:
    """A world vector seen by the sensor at every grid pose: ``(Rz(pan) Rx(roll) Ry(tilt))^T world``."""
    out = []
    for pan, roll, tilt in grid_poses_deg():
        out.append((_rot(2, pan) @ _rot(0, roll) @ _rot(1, tilt)).T @ world)
    return np.asarray(out, dtype=float)


def field_datasets(rng: np.random.Generator, case: Case, n_fits: int) -> tuple[list[FloatArray], float]:
    """``n_fits`` static datasets (45 poses) of the unit, and the field magnitude."""
    K, b = truth(case)
    if case.sensor is SensorKind.ACCEL:
        m, world, noise = 9.81, np.array([0.0, 0.0, 9.81]), ACCEL_NOISE_COUNTS
    else:
        inc = np.radians(70.0)
        m, world, noise = 1.0, np.array([np.cos(inc), 0.0, -np.sin(inc)]), MAG_NOISE_COUNTS
    c = body_directions(world)  # what a perfect sensor reads, output units
    u = np.linalg.solve(K, (c + b).T).T  # eq. 1 inverted
    # The mean of POSE_SAMPLES white-noise samples of sd ``noise`` is normal with sd noise / sqrt(n).
    means = u + rng.normal(scale=noise / np.sqrt(POSE_SAMPLES), size=(n_fits, *u.shape))
    return list(means), m


def gyro_datasets(rng: np.random.Generator, case: Case, n_fits: int) -> list[dict[int, GyroRotation]]:
    """``n_fits`` units' three rotation datasets (first and last rows the still windows' means)."""
    K, bias0 = truth(case)
    drift = np.array([4.0, -3.0, 2.0])  # raw counts from the first still window to the second
    m = ROTATION_SAMPLES
    t = np.arange(1, m + 1)
    profile = np.sin(np.pi * t / (m + 1)) ** 2  # an over-damped move, zero rate at both ends
    rate_dps = profile * ROTATION_DEG / (PERIOD_S * profile.sum())  # integrates to the angle exactly
    # The bias ramps linearly from the first window's level to the second's over the rotation rows.
    ramp = bias0 + np.outer(t / (m + 1), drift)
    period_err = rng.normal(scale=case.period_rel_sd, size=n_fits) if case.period_rel_sd else np.zeros(n_fits)
    units: list[dict[int, GyroRotation]] = [{} for _ in range(n_fits)]
    for axis in range(3):
        body_rate = np.zeros((m, 3))
        body_rate[:, axis] = rate_dps
        u = np.linalg.solve(K, body_rate.T).T + ramp  # eq. 1 inverted, c = body rate
        mean_b, mean_a, noise_sd = still_windows(rng, bias0, bias0 + drift, GYRO_NOISE_COUNTS, STILL_SAMPLES,
                                                 n_fits)
        moving = u + rng.normal(scale=GYRO_NOISE_COUNTS, size=(n_fits, m, 3))
        raw = np.concatenate([mean_b[:, None], moving, mean_a[:, None]], axis=1)
        for j in range(n_fits):
            units[j][axis] = GyroRotation(
                raw[j], ROTATION_DEG, PERIOD_S * (1 + period_err[j]), noise_sd[j],
                period_sd_s=PERIOD_S * case.period_rel_sd,
                still_counts=(STILL_SAMPLES, STILL_SAMPLES) if case.still_counts_known else None,
            )
    return units


def still_windows(rng: np.random.Generator, before: FloatArray, after: FloatArray, sd: float, samples: int,
                  n_fits: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """What a gyro dataset keeps of its two still windows of ``samples`` white-noise samples of ``sd`` about the
    raw levels ``before`` and ``after``: their means (n_fits, 3) each and the noise as the solver's assembler
    measures it (n_fits, 3), the sd (ddof 1) of both windows' samples about their own means. Drawn from their
    exact distributions rather than as the samples: each mean normal with sd / sqrt(samples), independent of
    the spread, whose sum of squares is sd^2 times a chi-square with 2 samples - 2 degrees of freedom."""
    mean_b = before + rng.normal(scale=sd / np.sqrt(samples), size=(n_fits, 3))
    mean_a = after + rng.normal(scale=sd / np.sqrt(samples), size=(n_fits, 3))
    noise_sd = sd * np.sqrt(rng.chisquare(2 * samples - 2, size=(n_fits, 3)) / (2 * samples - 1))
    return mean_b, mean_a, noise_sd


_UPPER = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


@dataclass(frozen=True)
class Fitters:
    """The fitters of a run of cases; their solvers are built once and serve every case, as in the service."""

    field: FieldFitter
    gyro: GyroFitter


def _gain_cells(res: object, model: GainModel, cells: list[tuple[int, int]]) -> tuple[list[float], list[float]]:
    """The estimate and reported sd of the gain matrix entries ``cells`` of one fit."""
    assert isinstance(res, SensorCalibration), getattr(res, "reason", res)
    g, s = np.array(res.gain, dtype=float), np.array(res.quality.gain_std, dtype=float)
    if model is GainModel.DIAGONAL:
        g, s = np.diag(g), np.diag(s)
    return [float(g[i, j]) for i, j in cells], [float(s[i, j]) for i, j in cells]


def run_case(case: Case, n_fits: int, seed: int, fitters: Fitters | None = None) -> Estimates:
    """Fit ``n_fits`` noisy datasets of the case's unit as one batch; the data depend on seed and case."""
    fitters = fitters or Fitters(FieldFitter(), GyroFitter())
    rng = np.random.default_rng([seed, zlib.crc32(case.name.encode())])
    K, b = truth(case)
    names: list[str] = []
    kinds: list[str] = []
    if case.sensor is SensorKind.GYRO:
        results = fitters.gyro.fit([GyroJob(r, model=case.model) for r in gyro_datasets(rng, case, n_fits)])
        cells = [(i, i) for i in range(3)] if case.model is GainModel.DIAGONAL else \
            [(i, i) for i in range(3)] + [(i, j) for i in range(3) for j in range(3) if i != j]
        names = [f"K[{i},{j}]" for i, j in cells]
        kinds = ["gain" if i == j else "cross-axis gain" for i, j in cells]
        true = np.array([K[i, j] for i, j in cells])
        est, sd = [], []
        for res in results:
            g, s = _gain_cells(res, case.model, cells)
            est.append(g)
            sd.append(s)
    else:
        datasets, m = field_datasets(rng, case, n_fits)
        results = fitters.field.fit([FieldJob(case.sensor, raw, field=m, model=case.model) for raw in datasets])
        cells = list(_UPPER[:3] if case.model is GainModel.DIAGONAL else _UPPER)
        names = [f"K[{i},{j}]" for i, j in cells] + [f"b[{i}]" for i in range(3)]
        kinds = ["gain" if i == j else "cross-axis gain" for i, j in cells] + ["bias"] * 3
        true = np.r_[[K[i, j] for i, j in cells], b]
        est, sd = [], []
        for res in results:
            g, s = _gain_cells(res, case.model, cells)
            assert isinstance(res, SensorCalibration)
            est.append(np.r_[g, res.bias])
            sd.append(np.r_[s, res.quality.bias_std])
    return Estimates(case, tuple(names), tuple(kinds), true, np.array(est, dtype=float), np.array(sd, dtype=float))


def figures(est: Estimates) -> list[KindFigures]:
    """sd ratio per parameter and 95 % coverage pooled over the parameters of each kind."""
    out = []
    for kind in dict.fromkeys(est.kinds):
        cols = [p for p, k in enumerate(est.kinds) if k == kind]
        e, s = est.estimate[:, cols], est.sd[:, cols]
        ratio = np.sqrt(np.mean(s**2, axis=0)) / np.std(e, axis=0, ddof=1)
        covered = np.abs(e - est.truth[cols]) <= Z95 * s
        out.append(KindFigures(kind, tuple(est.names[p] for p in cols), ratio, float(covered.mean()), len(e)))
    return out
