"""The station file (TOML): which gimbal, which ports, which IMU slots, which routine, which bus."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from shared.bus import BusConfig
from shared.fileconfig import load_toml
from shared.frozen import Frozen
from shared.site import Site
from shared.wire.keys import check_chunk
from stations.gimbal import GimbalConfig
from stations.imu.config import AdapterConfig
from stations.imu.line import LineFormat
from stations.retention import RetentionConfig
from stations.routine import Routine, SensorNoise, default_routine, load_routine
from stations.sim.world import SimConfig


class MaestroConfig(Frozen):
    port: str = "/dev/ttyACM0"
    #: Pololu protocol device number; None for the compact protocol.
    device: int | None = Field(default=None, ge=0, le=127)
    baudrate: int = 115200
    timeout_s: float = Field(default=0.2, gt=0)


class SlotConfig(Frozen):
    slot: int = Field(ge=0)
    port: str
    adapter: AdapterConfig = LineFormat()
    #: ADC rails of each sensor in raw counts (a value at a rail is saturated).
    accel_range: tuple[int, int] = (-32768, 32767)
    gyro_range: tuple[int, int] = (-32768, 32767)
    mag_range: tuple[int, int] = (-2048, 2047)
    #: Samples per published block.
    block_samples: int = Field(default=128, ge=1, le=65536)


class StillnessConfig(Frozen):
    """How still a unit must be in a static pose and the still windows of a gyro rotation: the standard
    deviation of each raw channel about the segment's mean, raw counts. The defaults suit 16-bit MEMS
    (MPU-9250 class: white noise about 7 gyro counts at +-500 deg/s, 55 accelerometer counts at +-2 g):
    a part four times noisier passes, a platform that swings by half a degree during a 1 s dwell does
    not (the gyro sees it; the accelerometer limit catches a swing of about 6 deg, or vibration)."""

    gyro_sd_max_counts: float = Field(default=50.0, gt=0)
    accel_sd_max_counts: float = Field(default=300.0, gt=0)


class SupervisionConfig(Frozen):
    """How the agent reopens a failed device (an IMU or the Maestro port): it waits ``backoff_first_s``,
    doubling after each failed attempt up to ``backoff_max_s`` (station clock), and after
    ``reopen_attempts`` failed attempts in a row it gives up: the station command then exits with its
    own code, so the service manager restarts it."""

    reopen_attempts: int = Field(default=20, ge=1)
    backoff_first_s: float = Field(default=0.5, gt=0)
    backoff_max_s: float = Field(default=10.0, gt=0)


class StationConfig(Frozen):
    station: str
    line: str = "line"
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    maestro: MaestroConfig = MaestroConfig()
    gimbal: GimbalConfig = GimbalConfig()
    slots: list[SlotConfig] = Field(min_length=1)
    #: Path of a routine TOML file (relative to the station file), or the report's routine by default.
    routine_file: Path | None = None
    #: The product the station's units are rated against (a product TOML file, relative to the station file;
    #: see shared/products/); without one the solver's default applies, and with neither a unit is UNRATED.
    product_file: Path | None = None
    stillness: StillnessConfig = StillnessConfig()
    #: Where the station stands (gravity, magnetic field) and its units' noise, for ``linecal routine check``'s
    #: prediction; without a site it assumes 9.81 m/s^2 and the simulator's 70 deg inclination.
    site: Site | None = None
    noise: SensorNoise = SensorNoise()
    supervision: SupervisionConfig = SupervisionConfig()
    retention: RetentionConfig = RetentionConfig()
    simulator: SimConfig | None = None

    @field_validator("station", "line")
    @classmethod
    def _chunk(cls, v: str) -> str:
        return check_chunk(v, "name")

    @field_validator("slots")
    @classmethod
    def _unique(cls, v: list[SlotConfig]) -> list[SlotConfig]:
        numbers = [s.slot for s in v]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"slot numbers must be unique, got {numbers}")
        return v

    def routine(self) -> Routine:
        return default_routine() if self.routine_file is None else load_routine(self.routine_file)


#: The folder under a ``--state-dir`` that holds the station's retained runs.
RETENTION_FOLDER = "station-retention"


def with_state_dir(config: StationConfig, state_dir: Path) -> StationConfig:
    """The files a station writes go under ``state_dir``: its retained runs (``<state_dir>/station-retention``)
    and the simulator's truth file."""
    retention = config.retention.model_copy(update={"dir": state_dir / RETENTION_FOLDER})
    config = config.model_copy(update={"retention": retention})
    sim = config.simulator
    if sim is None or sim.truth_out is None:
        return config
    return config.model_copy(update={"simulator": sim.model_copy(update={"truth_out": state_dir / sim.truth_out.name})})


def load_station(path: Path) -> StationConfig:
    return load_toml(path, StationConfig, ("routine_file", "product_file"),
                     nested={"simulator": ("truth_out",), "retention": ("dir",)})
