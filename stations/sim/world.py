"""A simulated station: clock, servo physics, a fake Maestro and one fake IMU per slot, by name.

pyserial opens ``linecalsim://<world>/<device>`` by looking the world up here, so worlds are registered
explicitly (``register``) and removed when the simulation ends (``unregister``).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from pydantic import Field

from shared.atomic import write_text_atomic
from shared.errors import ConfigError
from shared.frozen import Frozen
from stations.clock import Clock, ScaledClock, VirtualClock
from stations.gimbal import AXIS_NAMES, AngleOutOfRangeError, GimbalConfig
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.sim.faults import (
    CalWriteCorrupt,
    Fault,
    Lag,
    MountedRotated,
    MovedPose,
    RateError,
    ServoShort,
    ServoWear,
    fault_slot,
)
from stations.sim.imu_fake import FakeImu
from stations.sim.maestro_fake import FakeMaestro
from stations.sim.physics import GimbalPhysics, PotCurve, ServoModel, Stall, Wobble
from stations.sim.truth import Environment, UnitSpread, UnitTruth, random_unit


class SimDevice(Protocol):
    def write(self, data: bytes) -> None: ...
    def read_available(self) -> bytes: ...


class SimConfig(Frozen):
    """The ``[simulator]`` section of a station file: fake hardware behind ``linecalsim://`` ports.

    The simulated hardware does not share the fits' assumptions; each difference is on by default and
    configurable, so an end-to-end comparison with the truth can expose a model mismatch:

    - ``servos``: under-damped servos (pan, roll, tilt: ``ServoModel``) that overshoot a little and ring
      after the Maestro's pulse reaches its target, settled to well under 0.001 deg within the gimbal's
      0.3 s settle time;
    - ``pot_nonlinearity_deg``: the joint's actual angle differs from the commanded one by a smooth
      non-linearity of the servo's potentiometer, at most this much (0.19 deg: a 180 deg rotation turns
      180 +- up to 0.38 deg, typically +- 0.2);
    - ``spread.rate_error_sd_ppm``: each unit's sample rate is off by some ppm (sd 30); the unit samples the
      physics at its own times (``physics_hz`` steps, interpolated) and reports the mean body rate over
      each sample interval;
    - ``spread.gyro_warmup_sd_dps``, ``spread.gyro_warmup_tau_s``: a non-linear (exponential warm-up) gyro
      bias drift on top of the linear one eq. 8 interpolates;
    - ``spread.cross_axis``: small cross-axis gain terms (sd 0.002 of the nominal gain).

    ``faults`` adds named faults (``stations.sim.faults``). Every true parameter a unit is simulated with
    is in its ``UnitTruth`` (``truth_out``).
    """

    seed: int = 0
    #: Simulated seconds per real second at most (the agent's sleeps are paced to it).
    time_scale: float = Field(default=1.0, gt=0)
    #: The units' nominal sample rate (each is off by its ``rate_error_ppm``).
    rate_hz: float = Field(default=256.0, gt=0)
    #: Steps per simulated second of the servo physics.
    physics_hz: float = Field(default=1000.0, gt=0)
    #: Seconds of servo history kept for the IMUs; a reader further behind loses samples (a gap).
    keep_s: float = Field(default=60.0, gt=0)
    maestro_device: int = 12
    environment: Environment = Environment()
    spread: UnitSpread = UnitSpread()
    #: Servo models by gimbal axis, replacing the defaults (HS-785HB 2:1 on pan and roll, HS-645MG on tilt).
    servos: dict[Literal["pan", "roll", "tilt"], ServoModel] = {}
    pot_nonlinearity_deg: float = Field(default=0.19, ge=0)
    #: Potentiometer curves by gimbal axis, replacing the random ones of ``pot_nonlinearity_deg``: a rig
    #: whose angle errors are set, e.g. rotations that miss their target by a chosen angle.
    pot_curves: dict[Literal["pan", "roll", "tilt"], PotCurve] = {}
    #: True parameters per slot; a slot not listed gets a random unit from ``seed`` and ``spread``.
    units: dict[int, UnitTruth] = {}
    #: Insert a garbage line or frame every N samples (0: never), to exercise the adapters.
    garbage_every: int = Field(default=0, ge=0)
    #: Where to write the true parameters of every slot (JSON), for comparing calibrations.
    truth_out: Path | None = None
    faults: list[Fault] = []


_WORLDS: dict[str, SimWorld] = {}
_LOCK = threading.Lock()


class SimWorld:
    """The simulated devices of one station on ``clock``: a ``VirtualClock`` in-process (the station's agent
    drives it), a ``ScaledClock`` when the devices are served to another process."""

    def __init__(self, name: str, config: SimConfig, gimbal: GimbalConfig,
                 slots: dict[int, LineFormat | FrameFormat], clock: Clock | None = None) -> None:
        self.name = name
        self.config = config
        self.clock = clock or ScaledClock(config.time_scale)
        self._gimbal = gimbal
        self._slots = slots
        self.lags_injected = 0
        stalls: list[Stall] = []
        wobbles: list[Wobble] = []
        self._lags: list[Lag] = []
        for f in config.faults:
            slot = fault_slot(f)
            if slot is not None and slot not in slots:
                raise ConfigError(f"simulator fault {f.name} names slot {slot}, but the station has slots "
                                  f"{sorted(slots)}; name one of them")
            if isinstance(f, ServoShort):
                stalls.append(Stall(f.gimbal_axis, f.short_deg, f.min_span_deg))
            elif isinstance(f, MovedPose):
                try:
                    targets = gimbal.targets(f.pose)
                except AngleOutOfRangeError as exc:
                    raise ConfigError(f"simulator fault moved-pose: {exc}") from exc
                wobbles.append(Wobble({gimbal.axis(n).channel: q for n, q in targets.items()}, f.gimbal_axis,
                                      f.amplitude_deg, f.after_s, f.duration_s, f.visits))
            elif isinstance(f, Lag):
                if not isinstance(self.clock, VirtualClock):
                    raise ConfigError("simulator fault lag needs the station's own virtual clock: run the "
                                      "simulated station in-process (linecalsim:// ports), not served to another one")
                self._lags.append(f)
        rng = np.random.default_rng([config.seed, 1 << 20])  # the gimbal's own draws, apart from the units'
        pots = {n: PotCurve.random(rng, config.pot_nonlinearity_deg) for n in AXIS_NAMES}
        pots |= {str(k): v for k, v in config.pot_curves.items()}  # drawn all the same: the other draws stay
        servos = {str(k): v for k, v in config.servos.items()}
        self.physics = GimbalPhysics(self.clock, gimbal, config.physics_hz, servos, pots, config.keep_s,
                                     tuple(stalls), tuple(wobbles))
        if self._lags:
            self.physics.move_listeners.append(self._on_move)
        self.maestro = FakeMaestro(self.physics, config.maestro_device)
        self.imus: dict[int, FakeImu] = {}
        self.truth: dict[int, UnitTruth] = {}
        self.new_units(run=0)

    def _on_move(self, axis: str, span_deg: float) -> None:
        for lag in self._lags:
            if axis == lag.gimbal_axis and span_deg >= lag.min_span_deg and isinstance(self.clock, VirtualClock):
                self.clock.add_lag(lag.lag_s)
                self.lags_injected += 1

    def _with_faults(self, slot: int, truth: UnitTruth) -> UnitTruth:
        for f in self.config.faults:
            if isinstance(f, RateError) and f.slot == slot:
                ppm = ((1 + truth.rate_error_ppm * 1e-6) * (1 + f.fraction) - 1) * 1e6
                truth = truth.model_copy(update={"rate_error_ppm": ppm})
            elif isinstance(f, MountedRotated) and f.slot == slot:
                truth = truth.model_copy(update={"mounting_error_deg": f.rotation_deg})
        return truth

    def new_units(self, run: int) -> None:
        """Put a fresh batch of units in the slots (a new run): new true parameters, new noise. They stream
        from now on; sequence numbers go on from the units before them. A worn servo (``servo-wear``) is as
        worn as run ``run`` makes it."""
        present = self.physics.present_s()
        for f in self.config.faults:
            if isinstance(f, ServoWear):
                self.physics.set_wear(f.gimbal_axis, f.turn_error_rel(run))
        for slot, fmt in self._slots.items():
            rng = np.random.default_rng([self.config.seed, run, slot])
            truth = self.config.units.get(slot) or random_unit(rng, self.config.spread, self.config.environment)
            truth = self._with_faults(slot, truth)
            self.truth[slot] = truth
            old = self.imus.get(slot)
            corrupt = next(((f.index, f.bit) for f in self.config.faults
                            if isinstance(f, CalWriteCorrupt) and f.slot == slot), None)
            self.imus[slot] = FakeImu(
                self.physics, truth, self.config.environment, seed=int(rng.integers(2**31)),
                rate_hz=self.config.rate_hz, start_s=present, first_seq=old.next_seq_at(present) if old else 0,
                mounting_deg=self._gimbal.mounting_deg,
                output="framed" if isinstance(fmt, FrameFormat) else "line",
                line_format=fmt if isinstance(fmt, LineFormat) else None,
                garbage_every=self.config.garbage_every, corrupt_write=corrupt,
            )
        if self.config.truth_out is not None:
            self.write_truth(self.config.truth_out)

    def write_truth(self, path: Path) -> None:
        doc = {str(slot): t.model_dump(mode="json") for slot, t in self.truth.items()}
        write_text_atomic(path, json.dumps({"world": self.name, "units": doc}, indent=2))

    def device(self, name: str) -> SimDevice:
        if name == "maestro":
            return self.maestro
        if name.startswith("imu") and name[3:].isdigit() and int(name[3:]) in self.imus:
            return _ImuSlot(self, int(name[3:]))
        raise KeyError(name)

    def register(self) -> SimWorld:
        with _LOCK:
            _WORLDS[self.name] = self
        return self

    def unregister(self) -> None:
        with _LOCK:
            if _WORLDS.get(self.name) is self:
                del _WORLDS[self.name]


class _ImuSlot:
    """Follows the slot's current fake IMU across batches of units."""

    def __init__(self, world: SimWorld, slot: int) -> None:
        self.world = world
        self.slot = slot

    def write(self, data: bytes) -> None:
        self.world.imus[self.slot].write(data)

    def read_available(self) -> bytes:
        return self.world.imus[self.slot].read_available()


def lookup(world: str, device: str) -> SimDevice:
    with _LOCK:
        w = _WORLDS.get(world)
    if w is None:
        raise KeyError(f"no simulated station {world!r} is running in this process")
    try:
        return w.device(device)
    except KeyError:
        raise KeyError(f"simulated station {world!r} has no device {device!r} (maestro, imu0, imu1, ...)") from None
