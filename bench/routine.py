"""The report's routine against the fast one on the simulated station: cycle time and accuracy.

Each routine runs on simulated gimbals (the real agent, drivers and byte protocols on the simulator's
virtual clock, so a 96 s routine takes a few real seconds), ``--runs`` batches of ``--slots`` units each,
one fresh gimbal per batch (its own seed: its own servo potentiometer curves, as on a line of many
gimbals). Every batch goes through the solver's real assembler and batch fitter against the simulated
product, and every parameter is compared with the simulator's truth: the relative error of each
diagonal gain and the error of each bias in raw counts (``bias_raw``, see ``errors``; the gyro bias
drifts during a run, so only the gyro gains are compared). The table gives the sd of the errors over
all units of a routine, and the ratio fast / report per parameter (at most 1: the fast routine is at
least as accurate). The gyro gains' error is mostly the gimbal's own (its servos' potentiometers turn
180 +- 0.4 deg), the same for both routines since they turn the same angles: their rows "within a
gimbal" remove each batch's mean error.

    python -m bench.routine [--runs 10] [--slots 10] [--fast deploy/routine-fast.toml] [--seed 7] [--white-noise]

A second table puts every gain's and bias's measured sd beside the sd ``linecal routine check``
predicts (services/calibration/design.py), and their ratio measured / predicted. The prediction is made
at each unit's true diagonal gains and bias (``design.Nominal``; a magnetometer's hard iron moves it by
up to ~15 %), with the simulated units' white noise and the simulated servos' slew rates as
``routine check --config deploy/station-sim.toml`` knows them (a rotation faster than its servo lasts
longer than its pulse ramp, and its gyro gain sd grows with its samples); the population's predicted sd
is the root mean square over the units. Biases are compared here as calibration.json's ``b`` (output
units), as the prediction states them. ``--white-noise`` turns off what the prediction does not
describe: the units' cross-axis terms, the servos' pot non-linearity, the units' sample-rate error and
the gyro bias's warm-up and random walk (the linear drift stays: eq. 8 interpolates it exactly). The
measured sd is then the white-noise Monte-Carlo of the fits the prediction describes, and the ratios
are 1 within the sampling error of an sd from ``n`` units, about ``1 / sqrt(2 n)``.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from linecal.routine_check import routine_prediction, servo_timing
from services.calibration.design import Nominal
from services.solver.assembler import RunAssembler, RunReady
from services.solver.config import SolverConfig
from services.solver.fitting import BatchFitter, FitSettings, UnitFit
from shared.bus import BusConfig
from shared.product import builtin_path, load_product
from shared.records import SensorCalibration
from shared.wire.messages import GimbalState, RunAborted, RunCompleted, RunStarted, Segment
from shared.wire.samples import SampleBlockHeader
from stations.agent import StationAgent
from stations.clock import VirtualClock
from stations.config import MaestroConfig, SlotConfig, StationConfig
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import ServoTiming
from stations.imu.config import open_imu
from stations.maestro.driver import MaestroDriver
from stations.routine import Routine, SensorNoise, default_routine, load_routine
from stations.runner import open_maestro, open_slot_imu
from stations.sim.truth import UnitSpread, UnitTruth
from stations.sim.world import SimConfig, SimWorld

FAST_ROUTINE = Path(__file__).resolve().parent.parent / "deploy" / "routine-fast.toml"
#: Parameter names in table order: (sensor, what, axis).
PARAMETERS = [(s, w, a) for s in ("accel", "mag", "gyro") for w in ("gain", "bias") for a in "xyz"
              if not (s == "gyro" and w == "bias")]
#: The parameters compared with the prediction: gains relative, biases as ``b`` (output units).
PREDICTED = [(s, w, a) for s in ("accel", "mag", "gyro") for w in ("gain", "b") for a in "xyz"
             if not (s == "gyro" and w == "b")]


def sim_config(seed: int, time_scale: float, white_noise: bool = False) -> SimConfig:
    """The simulator of one batch; ``white_noise``: without what the prediction does not describe."""
    if not white_noise:
        return SimConfig(seed=seed, time_scale=time_scale)
    spread = UnitSpread(cross_axis=0.0, rate_error_sd_ppm=0.0, gyro_warmup_sd_dps=0.0, gyro_random_walk_dps=0.0)
    return SimConfig(seed=seed, time_scale=time_scale, pot_nonlinearity_deg=0.0, spread=spread)


@dataclass
class AssemblingPublisher:
    """Stands in for the bus: hands every block and event straight to the solver's assembler."""

    station: str
    assembler: RunAssembler
    ready: list[RunReady] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def solver_present(self, timeout_s: float = 2.0) -> bool:
        return True

    def _take(self, outcomes: list[object]) -> None:
        for o in outcomes:
            if isinstance(o, RunReady):
                self.ready.append(o)
            else:
                self.failed.append(str(getattr(o, "reason", o)))

    def samples(self, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> None:
        with self._lock:
            self._take(list(self.assembler.on_block(self.station, header, seq.copy(), data.copy())))

    def event(self, event: RunStarted | Segment | RunCompleted | RunAborted, ends_run: bool = True) -> None:
        with self._lock:
            self._take(list(self.assembler.on_event(self.station, event)))

    def state(self, state: GimbalState) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class Batch:
    cycle_s: float
    fits: list[UnitFit]
    truth: list[UnitTruth]
    gimbal: GimbalConfig
    rate_hz: float
    #: The simulated servos' slew rates and ring-down, as ``routine check --config`` knows them: a move
    #: faster than a servo's slew (the fast routine's rotations) lasts longer than its pulse ramp.
    servos: ServoTiming | None


def run_batch(routine: Routine, slots: int, seed: int, time_scale: float = 1000.0,
              white_noise: bool = False) -> Batch:
    """One run of ``routine`` on a fresh simulated gimbal with ``slots`` units, assembled and fitted; the
    fit's part of it (a verification phase needs the line's solver: the bench compares the fits)."""
    routine = routine.model_copy(update={"verify": None})
    name = f"bench{seed}"
    config = StationConfig(
        station=name, bus=BusConfig(connect=[]), maestro=MaestroConfig(port=f"linecalsim://{name}/maestro"),
        slots=[SlotConfig(slot=i, port=f"linecalsim://{name}/imu{i}") for i in range(slots)],
        product_file=builtin_path("sim-imu"), simulator=sim_config(seed, time_scale, white_noise),
    )
    assert config.simulator is not None
    clock = VirtualClock(time_scale)
    world = SimWorld(name, config.simulator, config.gimbal, {s.slot: s.adapter for s in config.slots},
                     clock).register()
    publisher = AssemblingPublisher(name, RunAssembler(SolverConfig(grace_s=1.0)))
    agent = StationAgent(config, MaestroDriver(config.maestro.port), {s.slot: open_imu(s.port, s.adapter)
                                                                       for s in config.slots},
                         publisher, clock, routine, reopen_imu=open_slot_imu,  # type: ignore[arg-type]
                         reopen_servos=open_maestro)
    try:
        t0 = clock.now()
        outcome = agent.run({s.slot: f"U{seed}-{s.slot}" for s in config.slots})
        cycle_s = clock.now() - t0
        if not outcome.completed or len(publisher.ready) != 1:
            raise SystemExit(f"run of {routine.name} (seed {seed}) did not complete: {outcome.reason} "
                             f"{publisher.failed}")
        truth = [world.truth[s.slot] for s in config.slots]
    finally:
        agent.close()
        world.unregister()
    limits = load_product(builtin_path("sim-imu")).limits()
    ready = publisher.ready[0]
    fits = BatchFitter(FitSettings()).fit(ready.datasets, [limits] * len(ready.datasets))
    return Batch(cycle_s, fits, truth, config.gimbal, config.simulator.rate_hz, servo_timing(config))


def errors(fit: UnitFit, truth: UnitTruth) -> dict[tuple[str, str, str], float]:
    """Per parameter: the diagonal gain's relative error and the error of ``bias_raw`` (``B = K^-1 b``, raw
    counts). The simulated units have cross-axis terms the diagonal model does not: its ``b = K_diag B``
    then differs from the true ``b = K B`` by the cross-axis terms times the bias (about 7e-4 m/s^2 for
    the simulated units, whatever the routine), while ``B`` is what a magnitude fit determines."""
    out: dict[tuple[str, str, str], float] = {}
    for sensor in ("accel", "mag", "gyro"):
        res = getattr(fit, sensor)
        true = getattr(truth, sensor)
        true_raw = np.linalg.solve(true.K, true.b)  # B = K^-1 b, raw counts
        for i, a in enumerate("xyz"):
            if isinstance(res, SensorCalibration):
                g = res.gain_diagonal()[i]
                out[(sensor, "gain", a)] = np.nan if g is None else g / true.K[i, i] - 1
                out[(sensor, "bias", a)] = res.bias_raw[i] - true_raw[i]
                out[(sensor, "b", a)] = _or_nan(res.bias[i]) - true.b[i]
            else:
                out[(sensor, "gain", a)] = out[(sensor, "bias", a)] = out[(sensor, "b", a)] = np.nan
    return out


def _or_nan(x: float | None) -> float:
    return np.nan if x is None else float(x)


def predicted_var(routine: Routine, gimbal: GimbalConfig, rate_hz: float, servos: ServoTiming | None,
                  truth: UnitTruth) -> dict[tuple[str, str, str], float]:
    """``routine check``'s predicted variance of every parameter of ``PREDICTED`` for one simulated unit:
    at its true diagonal gains and bias, with its white noise."""
    def diag(K: np.ndarray) -> tuple[float, float, float]:
        return float(K[0, 0]), float(K[1, 1]), float(K[2, 2])

    def vec(b: np.ndarray) -> tuple[float, float, float]:
        return float(b[0]), float(b[1]), float(b[2])

    nominal = Nominal(accel=diag(truth.accel.K), mag=diag(truth.mag.K), gyro=diag(truth.gyro.K),
                      accel_bias=vec(truth.accel.b), mag_bias=vec(truth.mag.b))
    noise = SensorNoise(rate_hz=rate_hz, accel_mps2=truth.accel.noise_sd, mag=truth.mag.noise_sd,
                        gyro_dps=truth.gyro.noise_sd)
    report = routine_prediction(routine, gimbal, noise, None, None, 1, servos, nominal=nominal)
    out: dict[tuple[str, str, str], float] = {}
    for sensor, what, a in PREDICTED:
        i = "xyz".index(a)
        sd = report["predicted_sd_rel"][sensor][i] if what == "gain" else report["predicted_sd"][sensor]["bias"][i]
        out[(sensor, what, a)] = np.nan if sd is None else float(sd) ** 2
    return out


@dataclass(frozen=True)
class Summary:
    cycle_s: list[float]
    sd: dict[tuple[str, str, str], float]
    #: The gyro gains' sd within a gimbal (each batch's mean error removed): without the gimbal's own
    #: angle errors (its servos' potentiometers), which are the same for both routines.
    sd_within: dict[tuple[str, str, str], float]
    units: int
    passed: int
    #: The sd of ``PREDICTED``'s parameters: measured against the truth, and as ``routine check``
    #: predicts them (root mean square over the units of the prediction at each unit's truth).
    measured: dict[tuple[str, str, str], float]
    predicted: dict[tuple[str, str, str], float]


def _within_sd(groups: list[list[float]]) -> float:
    dev = [v - float(np.mean(g)) for g in groups for v in g]
    return float(np.sqrt(np.sum(np.square(dev)) / (len(dev) - len(groups))))


def run_routine(routine: Routine, runs: int, slots: int, seed: int, white_noise: bool = False) -> Summary:
    cycles, errs, passed = [], [], 0
    batches: list[list[dict[tuple[str, str, str], float]]] = []
    variances: list[dict[tuple[str, str, str], float]] = []
    for r in range(runs):
        batch = run_batch(routine, slots, seed + r, white_noise=white_noise)
        cycles.append(batch.cycle_s)
        batches.append([])
        for fit, truth in zip(batch.fits, batch.truth, strict=True):
            errs.append(errors(fit, truth))
            variances.append(predicted_var(routine, batch.gimbal, batch.rate_hz, batch.servos, truth))
            batches[-1].append(errs[-1])
            verdicts = [getattr(fit, s).verdict.value for s in ("accel", "mag", "gyro")
                        if isinstance(getattr(fit, s), SensorCalibration)]
            failed_checks = [c for c in fit.checks if c.passed is False]
            passed += len(verdicts) == 3 and all(v == "PASS" for v in verdicts) and not failed_checks
    sd = {p: float(np.nanstd([e[p] for e in errs], ddof=1)) for p in PARAMETERS}
    within = {p: _within_sd([[e[p] for e in b] for b in batches]) for p in PARAMETERS if p[0] == "gyro"}
    measured = {p: float(np.nanstd([e[p] for e in errs], ddof=1)) for p in PREDICTED}
    predicted = {p: float(np.sqrt(np.nanmean([v[p] for v in variances]))) for p in PREDICTED}
    return Summary(cycles, sd, within, len(errs), passed, measured, predicted)


def _unit(sensor: str, what: str) -> str:
    if what == "gain":
        return "relative"
    return "counts" if what == "bias" else {"accel": "m/s^2", "mag": "field", "gyro": "deg/s"}[sensor]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10, help="batches per routine (default 10)")
    parser.add_argument("--slots", type=int, default=10, help="units per batch (default 10)")
    parser.add_argument("--fast", type=Path, default=FAST_ROUTINE, help="the fast routine file")
    parser.add_argument("--seed", type=int, default=7, help="seed of the first batch's gimbal and units")
    parser.add_argument("--white-noise", action="store_true",
                        help="simulate without cross-axis terms, pot non-linearity, sample-rate error and gyro "
                             "warm-up: the white-noise Monte-Carlo the prediction describes")
    args = parser.parse_args()
    if args.runs < 1 or args.slots < 1 or args.runs * args.slots < 3:
        parser.error("expected at least 3 units in all (--runs x --slots) to estimate a spread")
    routines = {"report": default_routine(), "fast": load_routine(args.fast)}
    t0 = time.perf_counter()
    res = {k: run_routine(r, args.runs, args.slots, args.seed, args.white_noise) for k, r in routines.items()}
    print(f"{args.runs} batches x {args.slots} units per routine, seeds {args.seed}..{args.seed + args.runs - 1}; "
          "sd of the error against the simulator's truth over all units"
          + ("; white noise only (--white-noise)" if args.white_noise else ""))
    print()
    print("| routine | simulated cycle time | units/h per gimbal | units | PASS |")
    print("|---|---|---|---|---|")
    for k, s in res.items():
        c = float(np.mean(s.cycle_s))
        print(f"| {routines[k].name} | {c:.1f} s | {args.slots * 3600 / c:,.0f} | {s.units} | {s.passed} |")
    print()
    print("| parameter | unit | report sd | fast sd | fast / report |")
    print("|---|---|---|---|---|")
    for p in PARAMETERS:
        a, b = res["report"].sd[p], res["fast"].sd[p]
        print(f"| {p[0]} {p[1]} {p[2]} | {_unit(p[0], p[1])} | {a:.2e} | {b:.2e} | {b / a:.2f} |")
    for p in res["report"].sd_within:
        a, b = res["report"].sd_within[p], res["fast"].sd_within[p]
        print(f"| {p[0]} {p[1]} {p[2]}, within a gimbal | relative | {a:.2e} | {b:.2e} | {b / a:.2f} |")
    print()
    units = res["report"].units
    print(f"measured against predicted sd (routine check, at each unit's truth); the sampling error of an sd "
          f"from {units} units is about {1 / np.sqrt(2 * units):.0%}")
    print()
    print("| parameter | unit | report predicted | report measured | measured / predicted "
          "| fast predicted | fast measured | measured / predicted |")
    print("|---|---|---|---|---|---|---|---|")
    for p in PREDICTED:
        cells = []
        for k in ("report", "fast"):
            pr, me = res[k].predicted[p], res[k].measured[p]
            cells += [f"{pr:.2e}", f"{me:.2e}", f"{me / pr:.2f}"]
        print(f"| {p[0]} {'bias' if p[1] == 'b' else p[1]} {p[2]} | {_unit(p[0], p[1])} | {' | '.join(cells)} |")
    print()
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
