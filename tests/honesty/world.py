"""Units drawn from the realistic simulator through the real line, each record beside the simulator's truth.

A *block* is one run of the in-process line (``linecal demo``'s: router, solver, results service, simulated
gimbals with every mismatch of the simulator on, a shipped routine with its verification), ``stations``
gimbals x ``slots`` units, seeded as ``linecal demo --seed`` seeds its stations. Nothing is made kinder
than the simulator's defaults (``Block`` refuses it): potentiometer non-linearity of at least 0.2 deg,
cross-axis terms, sample-rate errors, gyro bias drift, warm-up and random walk as ``UnitSpread`` has them.

Each block runs in its own process (``python -m tests.honesty.world BLOCK OUT``), at most ``jobs`` at a
time: the line is CPU-bound in one interpreter, and the simulated hardware runs on each agent's virtual
clock, so a block gives the same records however busy the machine is and whatever runs beside it.

A block leaves the results service's records under ``OUT/<serial>/<run id>/`` and ``OUT/world.json``: per
unit its record's path, the simulator's whole ``UnitTruth`` and environment, and what the gyro bias's
measurand needs: the unit's first sequence number and true sample rate, and the sample ranges of every
still window of its rotations as the station published them (its ``Segment`` events, taken off the bus).
"""

from __future__ import annotations

import json
import math
import os
import queue
import subprocess
import sys
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from shared.records import CalibrationRecord, load_record
from shared.sensor_model import FloatArray
from stations.sim.faults import GimbalAxis
from stations.sim.physics import PotCurve
from stations.sim.truth import Environment, UnitSpread, UnitTruth
from stations.sim.world import SimConfig

WORLD_FILE = "world.json"
SCHEMA = "linecal.honesty.world/1"
#: The least potentiometer non-linearity a block may have (the simulator's default is 0.19 deg).
MIN_POT_DEG = 0.2
GIMBAL_AXES: tuple[GimbalAxis, ...] = ("pan", "roll", "tilt")
ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Block:
    """One line run. ``rotation_miss_deg``: an imperfect rig whose 180 deg rotations all miss by that
    much (sign alternating by gimbal and axis), from set potentiometer curves of the simulator's own shape
    (first and third harmonic, peak ``rotation_miss_deg / 1.5``) instead of random ones."""

    name: str
    seed: int
    stations: int = 8
    slots: int = 2
    pot_nonlinearity_deg: float = MIN_POT_DEG
    rotation_miss_deg: float | None = None
    #: At most this many simulated seconds per real second (the line is CPU-bound well below it).
    time_scale: float = 1000.0
    #: The stations' routine, a file relative to the repository (None: the report's, as ``linecal demo``).
    routine: str | None = None

    def __post_init__(self) -> None:
        if self.pot_nonlinearity_deg < MIN_POT_DEG:
            raise ValueError(f"block {self.name}: pot non-linearity {self.pot_nonlinearity_deg} deg is kinder than "
                             f"the yardstick allows (at least {MIN_POT_DEG})")
        if self.rotation_miss_deg is not None and abs(self.rotation_miss_deg) < 1.5 * MIN_POT_DEG - 1e-12:
            raise ValueError(f"block {self.name}: a rotation miss of {self.rotation_miss_deg} deg needs a "
                             f"potentiometer curve under {MIN_POT_DEG} deg peak")

    @property
    def units(self) -> int:
        return self.stations * self.slots

    def station_name(self, i: int) -> str:
        return f"gimbal-{i + 1:02d}"  # as linecal demo names them

    def station_seed(self, i: int) -> int:
        return self.seed * 1000 + i  # as linecal demo seeds them

    def simulator(self, i: int) -> SimConfig:
        """Station ``i``'s simulator: the defaults (every mismatch on), the block's potentiometers."""
        sim = SimConfig(pot_nonlinearity_deg=self.pot_nonlinearity_deg, pot_curves=self.pot_curves(i))
        not_kinder(sim)
        return sim

    def pot_curves(self, i: int) -> dict[GimbalAxis, PotCurve]:
        if self.rotation_miss_deg is None:
            return {}
        peak = abs(self.rotation_miss_deg) / 1.5
        # from -90 to +90 deg the first harmonic turns 2 * 0.75 peak * cos(phase) extra; the third harmonic at
        # phase pi/2 adds nothing there but bends every other angle, as a random curve does
        return {axis: PotCurve(0.75 * peak, 0.0 if (i + j) % 2 == 0 else math.pi, 0.25 * peak, math.pi / 2)
                for j, axis in enumerate(GIMBAL_AXES)}


def not_kinder(sim: SimConfig) -> None:
    """Refuse a simulator with any mismatch smaller than the simulator's defaults."""
    default = SimConfig()
    spread, base = sim.spread, UnitSpread()
    kinder = [name for name in ("cross_axis", "rate_error_sd_ppm", "gyro_drift_sd_dps_per_s", "gyro_warmup_sd_dps",
                                "gyro_random_walk_dps", "gain_spread", "accel_noise_mps2", "gyro_noise_dps",
                                "mag_noise") if getattr(spread, name) < getattr(base, name)]
    if sim.pot_nonlinearity_deg < max(default.pot_nonlinearity_deg, MIN_POT_DEG) and not sim.pot_curves:
        kinder.append("pot_nonlinearity_deg")
    if sim.servos or sim.faults:
        kinder.append("servos/faults")
    if kinder:
        raise ValueError(f"the simulator is kinder than its defaults in {', '.join(kinder)}")


#: The main sample, 320 units on 160 gimbals: the demo's 8 gimbals x 2 units (seed 1, ``linecal demo``'s), six
#: more seeds of 12 gimbals and ten of the demo's own shape (two slots each: every gimbal draws its own
#: potentiometers). The demo-shaped blocks show how often an honest ``u`` meets the demo's own criterion.
DEMO = Block("demo", seed=1)
DEMO_SHAPED = tuple(Block(f"seed-{seed}", seed=seed) for seed in range(10, 20))
SAMPLE = (DEMO, Block("seed-2", seed=2, stations=12), Block("seed-3", seed=3, stations=12),
          Block("seed-4", seed=4, stations=12), Block("seed-5", seed=5, stations=12),
          Block("seed-6", seed=6, stations=12), Block("seed-7", seed=7, stations=12), *DEMO_SHAPED)
#: Independent units from an imperfect rig: every rotation misses 180 deg by 0.3 deg.
RIG = Block("rig-0.3", seed=77, rotation_miss_deg=0.3)
#: The demo's gimbals and units on the routine ``linecal routine design`` made (``linecal demo --routine``).
DESIGNED = Block("demo-30s", seed=1, routine="deploy/routine-30s.toml")


@dataclass(frozen=True)
class StillWindow:
    axis: str  # the rotation's axis, x y z
    kind: str  # still_before, still_after
    first_seq: int
    end_seq: int  # one past the last sample
    #: The gyro bias's random walk averaged over the window (deg/s), as the simulated unit drew it.
    walk_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class UnitSample:
    """One unit: its record and the truth it is judged against."""

    block: str
    serial: str
    station: str
    slot: int
    record: CalibrationRecord
    record_dir: Path
    truth: UnitTruth
    environment: Environment
    first_seq: int
    true_rate_hz: float
    still_windows: tuple[StillWindow, ...]
    rotation_miss_deg: float | None = None

    @property
    def gyro_bias_measurand(self) -> FloatArray:
        """What the record's gyro bias measures (deg/s): the true bias averaged over each still window of
        the rotations, then over the windows, as the record averages the windows' raw means: the drift's
        deterministic part and its random walk as the simulated unit drew it."""
        return gyro_bias_measurand(self.truth, self.first_seq, self.true_rate_hz, self.still_windows)


def gyro_bias_measurand(truth: UnitTruth, first_seq: int, true_rate_hz: float,
                        windows: Sequence[StillWindow]) -> FloatArray:
    if not windows:
        raise ValueError("no still windows: the gyro bias's measurand is not known")
    means = []
    for w in windows:
        t = (np.arange(w.first_seq, w.end_seq) - first_seq) / true_rate_hz  # sample k is made k / rate after start
        means.append(truth.gyro_bias_dps(t).mean(axis=0) + np.asarray(w.walk_dps))
    return np.asarray(np.mean(means, axis=0), dtype=float)


# -- one block, in this process ----------------------------------------------------------------------------
@dataclass
class _Segments:
    """The stations' ``Segment`` events as they come off the bus."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    by_run: dict[tuple[str, str], list[Any]] = field(default_factory=dict)

    def on_event(self, sample: Any) -> None:
        from shared.wire.messages import EVENT, Segment

        try:
            event = EVENT.validate_json(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(event, Segment):
            station = str(sample.key_expr).split("/")[-2]  # <line>/station/<sid>/events
            with self.lock:
                self.by_run.setdefault((station, event.run_id), []).append(event)

    def still_windows(self, station: str, run_id: str, slot: int) -> list[StillWindow]:
        """Each rotation's still windows before and after it (per step the last of each kind published, as
        the solver's assembler takes them)."""
        from shared.wire.messages import SegmentKind

        with self.lock:
            segs = list(self.by_run.get((station, run_id), []))
        by_step: dict[int, dict[SegmentKind, Any]] = {}
        for seg in sorted(segs, key=lambda s: s.index):
            if seg.kind is not SegmentKind.STATIC:
                by_step.setdefault(seg.step, {})[seg.kind] = seg
        out = []
        for parts in by_step.values():
            rot = parts.get(SegmentKind.ROTATION)
            if rot is None or rot.rotation_axis is None:
                continue
            for kind in (SegmentKind.STILL_BEFORE, SegmentKind.STILL_AFTER):
                seg = parts.get(kind)
                r = next((r for r in seg.ranges if r.slot == slot), None) if seg is not None else None
                if r is not None:
                    out.append(StillWindow(rot.rotation_axis, kind.value, r.first_seq, r.end_seq))
        return out


def run_block(block: Block, out: Path, report_timeout_s: float = 300.0) -> Path:
    """Run ``block`` on the in-process line into ``out``; returns the path of its ``world.json``."""
    import logging

    from linecal.inprocess import InProcessLine
    from shared.wire.results import RunReport

    logging.getLogger().setLevel(logging.WARNING)
    out.mkdir(parents=True, exist_ok=True)
    line = InProcessLine(out.resolve(), plots=False)
    try:
        segments = _Segments()
        sub = line.session().declare_subscriber(line.keys.all_stations("events"), segments.on_event)
        names = [block.station_name(i) for i in range(block.stations)]
        for i, name in enumerate(names):
            line.add_station(name, block.slots, block.time_scale, seed=block.station_seed(i),
                             simulator=block.simulator(i),
                             routine_file=ROOT / block.routine if block.routine is not None else None)
        worlds = {n: line.stations[n].world for n in names}  # kept: a closed station keeps its world object
        outcomes = line.run_all(close_after=True)
        reports: dict[str, RunReport] = {}
        while len(reports) < len(names) or not all(r.final for r in reports.values()):
            try:
                rep = line.monitor.reports.get(timeout=report_timeout_s)
            except queue.Empty:
                raise RuntimeError(f"block {block.name}: no final report from the solver within "
                                   f"{report_timeout_s:g} s for {sorted(set(names) - set(reports))}") from None
            ours = rep.station in outcomes and rep.run_id == outcomes[rep.station].run_id
            if ours and (rep.station not in reports or not reports[rep.station].final):
                reports[rep.station] = rep
        bad = {n: r.reason for n, r in reports.items() if r.status != "filed"}
        if bad:
            raise RuntimeError(f"block {block.name}: runs not filed: {bad}")
        units = []
        for i, name in enumerate(names):
            world = worlds[name]
            assert world is not None
            run_id = outcomes[name].run_id
            for slot, serial in sorted(line.stations[name].serials.items()):
                imu = world.imus[slot]
                windows = [replace(w, walk_dps=tuple(imu.random_walk_dps(w.first_seq - imu.first_seq,
                                                                          w.end_seq - imu.first_seq).mean(axis=0)))
                           for w in segments.still_windows(name, run_id, slot)]
                units.append({
                    "serial": serial, "station": name, "slot": slot, "run_id": run_id,
                    "record": f"{serial}/{run_id}/calibration.json",
                    "truth": world.truth[slot].model_dump(mode="json"),
                    "environment": world.config.environment.model_dump(mode="json"),
                    "first_seq": imu.first_seq, "true_rate_hz": imu.true_rate_hz,
                    "still_windows": [asdict(w) for w in windows],
                    "pot_curves": {k: asdict(v) for k, v in block.pot_curves(i).items()},
                })
        sub.undeclare()
    finally:
        line.close()
    doc = {"schema": SCHEMA, "block": asdict(block), "units": units}
    path = out / WORLD_FILE
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


# -- reading blocks back, running many -------------------------------------------------------------------
def load_block(out: Path) -> list[UnitSample]:
    doc = json.loads((out / WORLD_FILE).read_text())
    if doc.get("schema") != SCHEMA:
        raise ValueError(f"{out / WORLD_FILE}: not a {SCHEMA} file")
    block = Block(**doc["block"])
    samples = []
    for u in doc["units"]:
        path = out / u["record"]
        samples.append(UnitSample(
            block=block.name, serial=u["serial"], station=u["station"], slot=u["slot"],
            record=load_record(path.read_text()), record_dir=path.parent,
            truth=UnitTruth.model_validate(u["truth"]), environment=Environment.model_validate(u["environment"]),
            first_seq=u["first_seq"], true_rate_hz=u["true_rate_hz"],
            still_windows=tuple(StillWindow(**w) for w in u["still_windows"]),
            rotation_miss_deg=block.rotation_miss_deg,
        ))
    if len(samples) != block.units:
        raise RuntimeError(f"block {block.name}: {len(samples)} of {block.units} units have a record")
    return samples


def collect(blocks: Sequence[Block], root: Path, jobs: int | None = None, timeout_s: float = 900.0,
            reuse: bool = False) -> list[UnitSample]:
    """Run every block into ``root/<block name>`` (``jobs`` processes at a time, default 2, the largest
    blocks first so that the processes end together) and load them. ``reuse``: a block whose
    ``world.json`` is there already, made for the same block, is not run again."""
    jobs = jobs or min(2, os.cpu_count() or 1)

    def made(b: Block) -> bool:
        path = root / b.name / WORLD_FILE
        return path.is_file() and json.loads(path.read_text()).get("block") == asdict(b)

    def run(b: Block) -> None:
        out = root / b.name
        out.mkdir(parents=True, exist_ok=True)
        log = root / f"{b.name}.log"
        with log.open("wb") as f:
            try:
                code = subprocess.run([sys.executable, "-m", "tests.honesty.world", json.dumps(asdict(b)), str(out)],
                                      cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s).returncode
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"block {b.name} took longer than {timeout_s:g} s; its log: {log}") from None
        if code != 0:
            tail = log.read_text(errors="replace")[-3000:]
            raise RuntimeError(f"block {b.name} failed (exit {code}); the end of its log {log}:\n{tail}")

    todo = sorted((b for b in blocks if not (reuse and made(b))), key=lambda b: -b.units)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for done in [pool.submit(run, b) for b in todo]:
            done.result()
    return [s for b in blocks for s in load_block(root / b.name)]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m tests.honesty.world BLOCK_JSON OUT_DIR", file=sys.stderr)
        return 2
    path = run_block(Block(**json.loads(args[0])), Path(args[1]))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
