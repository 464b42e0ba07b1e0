"""The yardstick: every record's parameters against the simulator's truth, per parameter class.

For each parameter ``error = fitted - true`` and ``u`` = the record's stated standard uncertainty (its
``gain_std`` / ``bias_std`` entry). Gains are judged relative to the true diagonal gain (cross-axis terms
relative to the sensor's mean true diagonal gain), biases in output units; the scale-free figures (the
share of ``|error| <= 2u``, ``sd(error / u)``) do not depend on that choice. The gyro bias's truth is its
measurand (``UnitSample.gyro_bias_measurand``), the others' the simulator's ``K`` and ``b``.

Per unit and sensor (accelerometer, magnetometer) also the worst-direction calibrated vector error: over
seeded unit directions ``d`` and the field's magnitude ``m``, raw ``u = K^-1 (m d + b)`` with the true
``K``, ``b``, calibrated ``c = K_hat u - b_hat`` with the record's; ``max |c - m d| / m``.

``UncertaintyOf`` says what ``u`` each record states; the mutants (``halved``, ``without_term``) state less.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.records import SensorCalibration
from shared.sensor_model import FloatArray
from tests.honesty.world import UnitSample

SENSORS = ("accel", "mag", "gyro")
#: Output units of the biases, for the table.
BIAS_UNITS = {"accel": "m/s^2", "mag": "field", "gyro": "deg/s"}
#: The done-when figures.
WITHIN_2U = (0.93, 0.99)
SD_Z = (0.8, 1.25)
VECTOR_P95_MAX = {"accel": 6e-4, "mag": 8e-4}
GYRO_GAIN_RMS_MAX = 3e-4  # relative, every axis, the demo's 16 units
GYRO_DEMO_WITHIN_2U_MIN = 0.90
GYRO_DEMO_SD_Z_MAX = 1.5
#: Sixteen units' criteria on their errors against their stated u, pooled over a sensor's classes: a share
#: within 2u and a spread that 16 units can hold a stated u to (their sampling error is ~10 %).
DESIGNED_WITHIN_2U_MIN = 0.90
DESIGNED_SD_Z_MAX = 1.5
#: The designed routine's limits: every PASS gain within this of the truth (relative), every run's length on
#: its station's clock within this (s).
DESIGNED_GAIN_ERROR_MAX = 5e-3
DESIGNED_RUN_MAX_S = 32.0
DIRECTIONS = 2000
DIRECTIONS_SEED = 20100920

#: What a record states as ``u`` for one sensor: (gain-shaped, bias-shaped) arrays, NaN where not stated.
UncertaintyOf = Callable[[SensorCalibration], tuple[FloatArray, FloatArray]]


class NoBudgetError(ValueError):
    """A record states no uncertainty budget, so no term of it can be dropped."""


def _floats(values: object) -> FloatArray:
    return np.array(values, dtype=float)  # None -> nan


def stated(cal: SensorCalibration) -> tuple[FloatArray, FloatArray]:
    """The record's own ``gain_std`` and ``bias_std``."""
    return _floats(cal.quality.gain_std), _floats(cal.quality.bias_std)


def halved(cal: SensorCalibration) -> tuple[FloatArray, FloatArray]:
    """A mutant: the record's ``u`` halved."""
    g, b = stated(cal)
    return g / 2, b / 2


def budget_term(cal: SensorCalibration, name: str) -> tuple[FloatArray, FloatArray] | None:
    """The record's budget term ``name`` (gain-shaped, bias-shaped; unknown entries 0), None if it has none
    of that name; ``NoBudgetError`` if the record has no budget at all."""
    budget = cal.quality.uncertainty_budget
    if not budget:
        raise NoBudgetError(f"the {cal.sensor.value} calibration states no uncertainty budget "
                       "(quality.uncertainty_budget is empty)")
    terms = [t for t in budget if t.name == name]
    if not terms:
        return None
    g = np.sqrt(sum(np.nan_to_num(_floats(t.gain)) ** 2 for t in terms))
    b = np.sqrt(sum(np.nan_to_num(_floats(t.bias)) ** 2 for t in terms))
    return np.asarray(g, dtype=float), np.asarray(b, dtype=float)


def without_term(name: str) -> UncertaintyOf:
    """A mutant: the budget term ``name`` left out of the combined ``u``, ``sqrt(u^2 - term^2)``."""

    def of(cal: SensorCalibration) -> tuple[FloatArray, FloatArray]:
        g, b = stated(cal)
        term = budget_term(cal, name)
        if term is None:
            return g, b
        tg, tb = term
        if tg.shape != g.shape or tb.shape != b.shape:
            raise ValueError(f"the {cal.sensor.value} budget term {name!r} has the shapes {tg.shape} and {tb.shape}, "
                             f"its gain_std and bias_std {g.shape} and {b.shape}: a term is in the parameters' shape")
        return np.sqrt(np.maximum(g**2 - tg**2, 0.0)), np.sqrt(np.maximum(b**2 - tb**2, 0.0))

    return of


# -- entries per class ------------------------------------------------------------------------------------
@dataclass
class Entries:
    """One parameter class: an error and a ``u`` per parameter, with the axis (or ``(i, j)``) it belongs to."""

    name: str
    unit: str
    models: set[str] = field(default_factory=set)
    error: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    where: list[tuple[int, ...]] = field(default_factory=list)
    serials: list[str] = field(default_factory=list)
    #: Units whose sensor has no numbers (refused, not converged).
    missing: int = 0

    def add(self, serial: str, where: tuple[int, ...], error: float, u: float) -> None:
        self.serials.append(serial)
        self.where.append(where)
        self.error.append(error)
        self.u.append(u)


def class_names(sensor: str) -> tuple[str, str, str]:
    return f"{sensor} gain", f"{sensor} cross-axis gain", f"{sensor} bias"


def true_gain_and_bias(sample: UnitSample, sensor: str) -> tuple[FloatArray, FloatArray]:
    truth = getattr(sample.truth, sensor)
    bias = sample.gyro_bias_measurand if sensor == "gyro" else truth.b
    return truth.K, bias


@dataclass(frozen=True)
class Fitted:
    """One sensor's fitted parameters and the ``u`` stated for them (NaN: not stated)."""

    model: str
    gain: FloatArray  # (3,) diagonal or (3, 3)
    bias: FloatArray
    gain_u: FloatArray
    bias_u: FloatArray


def fitted(cal: object, u_of: UncertaintyOf = stated) -> Fitted | None:
    """A record's sensor as ``Fitted``; None for a sensor without numbers (refused, not converged)."""
    if not isinstance(cal, SensorCalibration):
        return None
    gu, bu = u_of(cal)
    return Fitted(cal.model.value, _floats(cal.gain), _floats(cal.bias), gu, bu)


def fitted_from_json(doc: dict[str, object]) -> Fitted:
    """``linecal fit ... --json``'s object as ``Fitted``."""
    return Fitted(str(doc["model"]), _floats(doc["gain"]), _floats(doc["bias"]), _floats(doc["gain_std"]),
                  _floats(doc["bias_std"]))


def add_sensor(out: dict[str, Entries], serial: str, sensor: str, fit: Fitted | None, K: FloatArray,
               b: FloatArray) -> None:
    """One unit's sensor into its classes (``class_names``), against the true ``K`` and ``b``; the
    cross-axis class only for a full model."""
    gain_name, cross_name, bias_name = class_names(sensor)
    g_cls = out.setdefault(gain_name, Entries(gain_name, "relative"))
    b_cls = out.setdefault(bias_name, Entries(bias_name, BIAS_UNITS[sensor]))
    if fit is None:
        g_cls.missing += 1
        b_cls.missing += 1
        return
    scale = float(np.mean(np.diag(K)))
    g_cls.models.add(fit.model)
    b_cls.models.add(fit.model)
    gain, gu = fit.gain, fit.gain_u
    if gain.ndim == 1:
        for i in range(3):
            g_cls.add(serial, (i,), (gain[i] - K[i, i]) / K[i, i], gu[i] / K[i, i])
    else:
        c_cls = out.setdefault(cross_name, Entries(cross_name, "relative to the diagonal"))
        c_cls.models.add(fit.model)
        symmetric = bool(np.allclose(gain, gain.T, rtol=0, atol=1e-12 * scale))
        for i in range(3):
            g_cls.add(serial, (i,), (gain[i, i] - K[i, i]) / K[i, i], gu[i, i] / K[i, i])
            for j in range(3):
                if j != i and (j > i or not symmetric):  # a symmetric K has three terms, not six
                    c_cls.add(serial, (i, j), (gain[i, j] - K[i, j]) / scale, gu[i, j] / scale)
    for i in range(3):
        b_cls.add(serial, (i,), fit.bias[i] - b[i], fit.bias_u[i])


def entries(samples: Iterable[UnitSample], u_of: UncertaintyOf = stated) -> dict[str, Entries]:
    """Every parameter of every record, by class (``class_names``)."""
    out: dict[str, Entries] = {}
    for s in samples:
        for sensor in SENSORS:
            K, b = true_gain_and_bias(s, sensor)
            add_sensor(out, s.serial, sensor, fitted(getattr(s.record, sensor), u_of), K, b)
    return out


@dataclass(frozen=True)
class ClassStats:
    name: str
    unit: str
    models: str
    n: int
    rms_error: float
    median_u: float
    within_2u: float
    mean_z: float
    sd_z: float
    #: Parameters without a stated ``u``, and units without numbers.
    no_u: int
    missing: int

    def failures(self, within: tuple[float, float] = WITHIN_2U, sd: tuple[float, float] = SD_Z) -> list[str]:
        out = []
        if self.missing:
            out.append(f"{self.missing} unit(s) without numbers")
        if self.no_u:
            out.append(f"{self.no_u} of {self.n} parameters state no u")
        if not within[0] <= self.within_2u <= within[1]:
            out.append(f"within 2u {self.within_2u:.4f} not in [{within[0]}, {within[1]}]")
        if not sd[0] <= self.sd_z <= sd[1]:
            out.append(f"sd(error/u) {self.sd_z:.4g} not in [{sd[0]}, {sd[1]}]")
        return out


def stats(e: Entries, axis: int | None = None) -> ClassStats:
    """The class's figures (over one axis's parameters only with ``axis``). A parameter without ``u``
    counts as not within 2u and is left out of ``sd(error/u)``."""
    keep = [k for k, w in enumerate(e.where) if axis is None or w[0] == axis]
    err = np.array([e.error[k] for k in keep], dtype=float)
    u = np.array([e.u[k] for k in keep], dtype=float)
    stated_u = np.isfinite(u) & (u >= 0)
    n = len(err)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = err[stated_u] / u[stated_u]
    within = float(np.sum(np.abs(err[stated_u]) <= 2 * u[stated_u]) / n) if n else math.nan
    return ClassStats(
        name=e.name if axis is None else f"{e.name} {'xyz'[axis]}", unit=e.unit, models="/".join(sorted(e.models)),
        n=n, rms_error=float(np.sqrt(np.mean(err**2))) if n else math.nan,
        median_u=float(np.median(u[stated_u])) if stated_u.any() else math.nan, within_2u=within,
        mean_z=float(np.mean(z)) if len(z) else math.nan,
        sd_z=float(np.std(z, ddof=1)) if len(z) > 1 else math.nan,
        no_u=int(n - stated_u.sum()), missing=e.missing,
    )


def all_stats(samples: Sequence[UnitSample], u_of: UncertaintyOf = stated) -> dict[str, ClassStats]:
    """Every class's figures, in the order of ``SENSORS`` and ``class_names``."""
    return ordered_stats(entries(samples, u_of))


def ordered_stats(found: dict[str, Entries]) -> dict[str, ClassStats]:
    order = [name for sensor in SENSORS for name in class_names(sensor) if name in found]
    return {name: stats(found[name]) for name in order}


# -- the worst direction -----------------------------------------------------------------------------------
def directions(n: int = DIRECTIONS, seed: int = DIRECTIONS_SEED) -> FloatArray:
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), dtype=float)


def vector_error(K: FloatArray, b: FloatArray, K_hat: FloatArray, b_hat: FloatArray, m: float,
                 dirs: FloatArray) -> float:
    """``max over d of |K_hat K^-1 (m d + b) - b_hat - m d| / m``."""
    raw = np.linalg.solve(K, (m * dirs + b).T).T
    c = raw @ K_hat.T - b_hat
    return float(np.max(np.linalg.norm(c - m * dirs, axis=1)) / m)


def worst_direction_errors(samples: Iterable[UnitSample], sensor: str, dirs: FloatArray | None = None) -> list[float]:
    """Per unit the worst-direction calibrated vector error of ``sensor`` (inf: no numbers)."""
    dirs = directions() if dirs is None else dirs
    out = []
    for s in samples:
        cal = getattr(s.record, sensor)
        if not isinstance(cal, SensorCalibration):
            out.append(math.inf)
            continue
        gain = _floats(cal.gain)
        K_hat = np.diag(gain) if gain.ndim == 1 else gain
        m = s.environment.gravity_mps2 if sensor == "accel" else s.environment.field_magnitude
        truth = getattr(s.truth, sensor)
        out.append(vector_error(truth.K, truth.b, K_hat, _floats(cal.bias), m, dirs))
    return out


@dataclass(frozen=True)
class VectorStats:
    sensor: str
    n: int
    p95: float
    max: float
    median: float


def vector_stats(samples: Sequence[UnitSample], sensor: str) -> VectorStats:
    errs = np.array(worst_direction_errors(samples, sensor))
    return VectorStats(sensor, len(errs), float(np.percentile(errs, 95)), float(errs.max()), float(np.median(errs)))


# -- the budget's biggest term ------------------------------------------------------------------------------
def biggest_term(samples: Iterable[UnitSample], class_name: str) -> str:
    """The budget term (by name) with the largest sum of squares over the class's parameters in every
    record; ``NoBudgetError`` if a record of that sensor states none."""
    sensor, part = class_name.split(" ", 1)
    totals: dict[str, float] = {}
    for s in samples:
        cal = getattr(s.record, sensor)
        if not isinstance(cal, SensorCalibration):
            continue
        if not cal.quality.uncertainty_budget:
            raise NoBudgetError(f"{s.serial}: the {sensor} calibration states no uncertainty budget "
                           "(quality.uncertainty_budget is empty), so no term of it can be dropped")
        for t in cal.quality.uncertainty_budget:
            g, b = np.nan_to_num(_floats(t.gain)), np.nan_to_num(_floats(t.bias))
            if part == "bias":
                v = float(np.sum(b**2))
            elif part == "gain":
                v = float(np.sum(np.diag(g) ** 2) if g.ndim == 2 else np.sum(g**2))
            else:  # cross-axis
                v = float(np.sum(g**2) - np.sum(np.diag(g) ** 2)) if g.ndim == 2 else 0.0
            totals[t.name] = totals.get(t.name, 0.0) + v
    if not totals:
        raise NoBudgetError(f"no record states a budget for {class_name}")
    return max(totals, key=lambda k: totals[k])


# -- the table ------------------------------------------------------------------------------------------------
def _g(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.3g}"


def class_table(rows: Iterable[ClassStats], within: tuple[float, float] = WITHIN_2U,
                sd: tuple[float, float] = SD_Z) -> str:
    header = ["class", "model", "unit", "n", "rms error", "median u", "within 2u", "mean(e/u)", "sd(e/u)", "verdict"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        fails = r.failures(within, sd)
        within_text = "-" if not math.isfinite(r.within_2u) else f"{r.within_2u:.3f}"
        cells = [r.name, r.models, r.unit, str(r.n), _g(r.rms_error), _g(r.median_u), within_text, _g(r.mean_z),
                 _g(r.sd_z), "ok" if not fails else "FAIL: " + "; ".join(fails)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def vector_table(rows: Iterable[VectorStats]) -> str:
    lines = ["| sensor | units | worst-direction error p95 | median | max | limit (p95) | verdict |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        limit = VECTOR_P95_MAX[r.sensor]
        ok = r.p95 <= limit
        lines.append(f"| {r.sensor} | {r.n} | {_g(r.p95)} | {_g(r.median)} | {_g(r.max)} | {limit:g} | "
                     f"{'ok' if ok else f'FAIL: {r.p95 / limit:.1f}x the limit'} |")
    return "\n".join(lines)


def gyro_demo_rows(samples: Sequence[UnitSample]) -> list[ClassStats]:
    """The gyro gain of the demo's units, per axis and together."""
    e = entries(samples)["gyro gain"]
    return [stats(e, axis) for axis in range(3)] + [stats(e)]


def gyro_demo_failures(rows: Sequence[ClassStats]) -> list[str]:
    out = []
    for r in rows[:3]:
        if not r.rms_error <= GYRO_GAIN_RMS_MAX:
            out.append(f"{r.name}: rms error {r.rms_error:.3g} > {GYRO_GAIN_RMS_MAX:g}")
    pooled = rows[3]
    if not pooled.within_2u >= GYRO_DEMO_WITHIN_2U_MIN:
        out.append(f"{pooled.name}: within 2u {pooled.within_2u:.3f} < {GYRO_DEMO_WITHIN_2U_MIN}")
    if not pooled.sd_z <= GYRO_DEMO_SD_Z_MAX:
        out.append(f"{pooled.name}: sd(error/u) {_g(pooled.sd_z)} > {GYRO_DEMO_SD_Z_MAX}")
    return out


def honest_block_pass_probability(gains: int, share: float = GYRO_DEMO_WITHIN_2U_MIN) -> float:
    """How often a block of ``gains`` gyro gains with an honest ``u`` (``error / u`` standard normal) has at
    least ``share`` of them within 2u: the binomial of P(|z| <= 2)."""
    p = math.erf(2 / math.sqrt(2))
    need = math.ceil(share * gains - 1e-9)
    return sum(math.comb(gains, k) * p**k * (1 - p) ** (gains - k) for k in range(need, gains + 1))


def binomial_quantile(n: int, p: float, tail: float) -> int:
    """The largest ``k`` with P(X >= k) >= 1 - ``tail`` for X ~ Binomial(n, p)."""
    at_least = 0.0
    for k in range(n, -1, -1):
        at_least += math.comb(n, k) * p**k * (1 - p) ** (n - k)
        if at_least >= 1 - tail:
            return k
    return 0


@dataclass(frozen=True)
class DemoShapedBlocks:
    """The demo's criterion (>= 90 % of a block's gyro gains within 2u) over every block of the demo's shape."""

    rows: list[tuple[str, int, int]]  # block, gains within 2u, gains
    honest_p: float  # how often an honest u meets it per block
    least: int  # blocks an honest u meets it in, at the 1 % tail

    @property
    def met(self) -> int:
        return sum(1 for _, k, n in self.rows if k >= math.ceil(GYRO_DEMO_WITHIN_2U_MIN * n - 1e-9))


def demo_shaped_blocks(samples: Sequence[UnitSample], shape: int = 16) -> DemoShapedBlocks:
    """Per block of ``shape`` units (the demo's 8 gimbals x 2): its gyro gains within 2u."""
    by_block: dict[str, list[UnitSample]] = {}
    for s in samples:
        by_block.setdefault(s.block, []).append(s)
    rows = []
    for name, units in sorted(by_block.items()):
        if len(units) != shape:
            continue
        e = entries(units)["gyro gain"]
        z = np.array(e.error) / np.array(e.u)
        rows.append((name, int(np.sum(np.abs(z) <= 2)), len(z)))
    gains = rows[0][2] if rows else 3 * shape
    p = honest_block_pass_probability(gains)
    return DemoShapedBlocks(rows, p, binomial_quantile(len(rows), p, 0.01))


def demo_shaped_table(blocks: DemoShapedBlocks) -> str:
    cells = ", ".join(f"{name} {k}/{n}" for name, k, n in blocks.rows)
    return (f"the demo's criterion (>= {GYRO_DEMO_WITHIN_2U_MIN:.0%} of 48 gyro gains within 2u) per block of its "
            f"shape: met by {blocks.met} of {len(blocks.rows)} ({cells}); an honest u meets it in "
            f"{blocks.honest_p:.1%} of blocks, in at least {blocks.least} of {len(blocks.rows)} but 1 % of the time")


def gyro_demo_table(rows: Sequence[ClassStats]) -> str:
    header = ["demo gyro gain", "n", "rms error (relative)", "limit", "median u", "within 2u", "sd(e/u)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for k, r in enumerate(rows):
        limit = (f"{GYRO_GAIN_RMS_MAX:g}" if k < 3
                 else f">= {GYRO_DEMO_WITHIN_2U_MIN} within, sd <= {GYRO_DEMO_SD_Z_MAX}")
        within_text = "-" if not math.isfinite(r.within_2u) else f"{r.within_2u:.3f}"
        lines.append(f"| {r.name} | {r.n} | {_g(r.rms_error)} | {limit} | {_g(r.median_u)} | {within_text} | "
                     f"{_g(r.sd_z)} |")
    return "\n".join(lines)


def sensor_entries(samples: Sequence[UnitSample], sensor: str) -> Entries:
    """A sensor's classes pooled (gains, cross-axis gains, biases): its every parameter's error and ``u``."""
    found = entries(samples)
    pooled = Entries(f"{sensor} (every parameter)", "error / u")
    for name in class_names(sensor):
        e = found.get(name)
        if e is not None:
            for k in range(len(e.error)):
                # z = error / u with a u of 1: a parameter without a stated u is never within 2u
                pooled.add(e.serials[k], e.where[k], e.error[k] / e.u[k] if e.u[k] > 0 else math.nan, 1.0)
            pooled.missing = max(pooled.missing, e.missing)
    return pooled


def designed_rows(samples: Sequence[UnitSample]) -> list[ClassStats]:
    """Each sensor's errors over its stated ``u``, pooled (``sensor_entries``)."""
    return [stats(sensor_entries(samples, s)) for s in SENSORS]


def designed_failures(samples: Sequence[UnitSample]) -> list[str]:
    """What the designed routine's units miss: a unit not PASS, a run longer than its limit, a gain further from
    the truth than its limit, a sensor's errors not within its stated u (``DESIGNED_*``), the demo's gyro
    criteria (rms, share within 2u, spread)."""
    out = [f"{u.serial}: {u.record.verdict.value}, failed {u.record.failed_checks()}" for u in samples
           if u.record.verdict.value != "PASS"]
    out += [f"{u.serial}: its run took {u.record.cycle_s} s on its station's clock (at most {DESIGNED_RUN_MAX_S:g})"
            for u in samples if u.record.cycle_s is None or u.record.cycle_s > DESIGNED_RUN_MAX_S]
    for u in samples:
        for sensor in SENSORS:
            cal = getattr(u.record, sensor)
            K, _ = true_gain_and_bias(u, sensor)
            gain = np.diag(_floats(cal.gain)) if isinstance(cal, SensorCalibration) else np.full(3, np.nan)
            err = np.abs(gain / np.diag(K) - 1)
            if not np.all(err <= DESIGNED_GAIN_ERROR_MAX):
                out.append(f"{u.serial} {sensor}: gain error {np.nanmax(err):.3g} (at most "
                           f"{DESIGNED_GAIN_ERROR_MAX:g})")
    for r in designed_rows(samples):
        if not r.within_2u >= DESIGNED_WITHIN_2U_MIN:
            out.append(f"{r.name}: within 2u {r.within_2u:.3f} < {DESIGNED_WITHIN_2U_MIN}")
        if not r.sd_z <= DESIGNED_SD_Z_MAX:
            out.append(f"{r.name}: sd(error/u) {_g(r.sd_z)} > {DESIGNED_SD_Z_MAX}")
    return out + gyro_demo_failures(gyro_demo_rows(samples))


def designed_table(samples: Sequence[UnitSample]) -> str:
    runs = [u.record.cycle_s for u in samples if u.record.cycle_s is not None]
    waits = [u.record.verification.fit_wait_s for u in samples
             if u.record.verification is not None and u.record.verification.fit_wait_s is not None]
    head = (f"the {len(samples)} units of the designed routine ({len(runs)} with a run length: "
            f"{min(runs, default=math.nan):.2f}-{max(runs, default=math.nan):.2f} s on the stations' clocks, "
            f"and {min(waits, default=math.nan):.1f}-{max(waits, default=math.nan):.1f} s (real) waiting for the "
            f"fit), error / u pooled per sensor (within 2u at least {DESIGNED_WITHIN_2U_MIN}, sd at most "
            f"{DESIGNED_SD_Z_MAX}):")
    return "\n".join([head, class_table(designed_rows(samples), (DESIGNED_WITHIN_2U_MIN, 1.0),
                                         (0.0, DESIGNED_SD_Z_MAX)), gyro_demo_table(gyro_demo_rows(samples))])


def report(samples: Sequence[UnitSample], demo: Sequence[UnitSample], designed: Sequence[UnitSample] = ()) -> str:
    """The whole table: every class over ``samples``, the vector errors, the demo's gyro gains, and the designed
    routine's units."""
    n_units = len(samples)
    blocks = sorted({s.block for s in samples})
    parts = [f"{n_units} units from the simulator through the line (blocks {', '.join(blocks)}); "
             f"within 2u in [{WITHIN_2U[0]}, {WITHIN_2U[1]}] and sd(error/u) in [{SD_Z[0]}, {SD_Z[1]}] per class:",
             class_table(all_stats(samples).values()), "",
             f"worst-direction calibrated vector error over {DIRECTIONS} directions, relative to the field:",
             vector_table(vector_stats(samples, s) for s in ("accel", "mag")), "",
             f"the demo's {len(demo)} units (8 gimbals x 2, seed 1):", gyro_demo_table(gyro_demo_rows(demo)), "",
             demo_shaped_table(demo_shaped_blocks(samples))]
    if designed:
        parts += ["", designed_table(designed)]
    return "\n".join(parts)
