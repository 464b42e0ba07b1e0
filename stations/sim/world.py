"""A simulated station: clock, servo physics, a fake Maestro and one fake IMU per slot, by name.

pyserial opens ``linecalsim://<world>/<device>`` by looking the world up here, so worlds are registered
explicitly (``register``) and removed when the simulation ends (``unregister``).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.atomic import write_text_atomic
from stations.clock import Clock, ScaledClock
from stations.gimbal import GimbalConfig
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.sim.imu_fake import FakeImu
from stations.sim.maestro_fake import FakeMaestro
from stations.sim.physics import GimbalPhysics
from stations.sim.truth import Environment, UnitSpread, UnitTruth, random_unit


class SimDevice(Protocol):
    def write(self, data: bytes) -> None: ...
    def read_available(self) -> bytes: ...


class SimConfig(BaseModel):
    """The ``[simulator]`` section of a station file: fake hardware behind ``linecalsim://`` ports."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    seed: int = 0
    #: Clock seconds per real second; the station's routine timings run on the same clock.
    time_scale: float = Field(default=1.0, gt=0)
    rate_hz: float = Field(default=256.0, gt=0)
    maestro_device: int = 12
    environment: Environment = Environment()
    spread: UnitSpread = UnitSpread()
    #: True parameters per slot; a slot not listed gets a random unit from ``seed`` and ``spread``.
    units: dict[int, UnitTruth] = {}
    #: Insert a garbage line or frame every N samples (0: never), to exercise the adapters.
    garbage_every: int = Field(default=0, ge=0)
    #: Where to write the true parameters of every slot (JSON), for comparing calibrations.
    truth_out: Path | None = None


_WORLDS: dict[str, SimWorld] = {}
_LOCK = threading.Lock()


class SimWorld:
    def __init__(self, name: str, config: SimConfig, gimbal: GimbalConfig,
                 slots: dict[int, LineFormat | FrameFormat], clock: Clock | None = None) -> None:
        self.name = name
        self.config = config
        self.clock = clock or ScaledClock(config.time_scale)
        self.physics = GimbalPhysics(self.clock, gimbal, config.rate_hz)
        self.maestro = FakeMaestro(self.physics, config.maestro_device)
        self.imus: dict[int, FakeImu] = {}
        self.truth: dict[int, UnitTruth] = {}
        self._gimbal = gimbal
        self._slots = slots
        self.new_units(run=0)

    def new_units(self, run: int) -> None:
        """Put a fresh batch of units in the slots (a new run): new true parameters, new noise."""
        for slot, fmt in self._slots.items():
            rng = np.random.default_rng([self.config.seed, run, slot])
            truth = self.config.units.get(slot) or random_unit(rng, self.config.spread, self.config.environment)
            self.truth[slot] = truth
            self.imus[slot] = FakeImu(
                self.physics, truth, self.config.environment, seed=int(rng.integers(2**31)),
                mounting_deg=self._gimbal.mounting_deg,
                output="framed" if isinstance(fmt, FrameFormat) else "line",
                line_format=fmt if isinstance(fmt, LineFormat) else None,
                garbage_every=self.config.garbage_every,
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
