"""The gimbal: three servo axes on a Maestro, angles mapped linearly to pulse widths.

The Maestro silently clamps a target outside its Min/Max, so an angle outside an axis's range is
refused here instead. A move is complete when Get Position equals every target (polled: Get Moving
State is unreliable on the Micro Maestro) and the settle time has passed.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from pydantic import Field, model_validator

from shared.errors import DeviceError, LinecalError
from shared.frozen import Frozen
from shared.wire.messages import Pose
from stations.clock import Clock
from stations.maestro.driver import ServoController

AXIS_NAMES = ("pan", "roll", "tilt")


class AngleOutOfRangeError(LinecalError):
    """An angle outside an axis's range was asked for."""


#: Longest pulse a Maestro target can hold: 14 bits of quarter-microseconds.
MAX_PULSE_US = 0x3FFF / 4


class AxisConfig(Frozen):
    """One servo axis: the Maestro pulse range and the angles at its two ends, mapped linearly.

    ``min_deg`` is the angle at ``min_us`` and ``max_deg`` the angle at ``max_us``. An axis whose angle
    falls as the pulse rises (a gear pair, a servo mounted the other way) gives ``min_deg > max_deg``,
    e.g. ``min_deg = 180, max_deg = -180``; its range is still ``-180..180`` deg (``low_deg..high_deg``).
    """

    channel: int = Field(ge=0, le=23)
    min_us: float = Field(gt=0, le=MAX_PULSE_US)
    max_us: float = Field(gt=0, le=MAX_PULSE_US)
    min_deg: float
    max_deg: float
    #: Maestro speed limit (0.25 us per 10 ms; 0 = none) and acceleration limit (0..255).
    speed: int = Field(default=0, ge=0, le=16383)
    acceleration: int = Field(default=0, ge=0, le=255)

    @model_validator(mode="after")
    def _ordered(self) -> AxisConfig:
        if self.min_us >= self.max_us:
            raise ValueError(f"min_us < max_us is required (got {self.min_us:g} and {self.max_us:g}); for an axis "
                             "turning the other way swap min_deg and max_deg instead")
        if self.min_deg == self.max_deg:
            raise ValueError(f"min_deg and max_deg must differ (both {self.min_deg:g}): they are the angles at "
                             "min_us and max_us")
        return self

    @property
    def reversed(self) -> bool:
        """The angle falls as the pulse width rises."""
        return self.min_deg > self.max_deg

    @property
    def low_deg(self) -> float:
        return min(self.min_deg, self.max_deg)

    @property
    def high_deg(self) -> float:
        return max(self.min_deg, self.max_deg)

    @property
    def deg_per_us(self) -> float:
        """Signed slope of the mapping (negative for a reversed axis)."""
        return (self.max_deg - self.min_deg) / (self.max_us - self.min_us)

    def to_qus(self, angle_deg: float, name: str) -> int:
        if not self.low_deg <= angle_deg <= self.high_deg:
            raise AngleOutOfRangeError(
                f"{name} angle {angle_deg:g} deg is outside the axis range {self.low_deg:g}..{self.high_deg:g} "
                "deg; the Maestro would clamp it silently. Use an angle inside the range."
            )
        us = self.min_us + (angle_deg - self.min_deg) / (self.max_deg - self.min_deg) * (self.max_us - self.min_us)
        return round(us * 4)

    def to_deg(self, qus: int) -> float:
        us = qus / 4
        return self.min_deg + (us - self.min_us) / (self.max_us - self.min_us) * (self.max_deg - self.min_deg)


def _hs785(channel: int) -> AxisConfig:
    # HS-785HB through a 2:1 gearbox, about 1.7 s per 180 deg: speed 6 ramps the pulse at 109 deg/s
    return AxisConfig(channel=channel, min_us=1248, max_us=1744, min_deg=-180, max_deg=180, speed=6)


class GimbalConfig(Frozen):
    """Defaults: the report's gimbal (pan ch 0, roll ch 1 on HS-785HB; tilt ch 2 on HS-645MG)."""

    pan: AxisConfig = _hs785(0)
    roll: AxisConfig = _hs785(1)
    # HS-645MG, about 0.7 s per 180 deg: speed 100 ramps the pulse at 220 deg/s
    tilt: AxisConfig = AxisConfig(channel=2, min_us=496, max_us=2544, min_deg=-90, max_deg=90, speed=100)
    #: Sensor mounting on the tilt platform, fixed-axis angles (deg): x, then y, then z.
    mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    settle_s: float = Field(default=0.3, ge=0)
    poll_s: float = Field(default=0.02, gt=0)
    move_timeout_s: float = Field(default=15.0, gt=0)

    def axis(self, name: str) -> AxisConfig:
        cfg: AxisConfig = getattr(self, name)
        return cfg

    def targets(self, pose: Pose) -> dict[str, int]:
        """Quarter-microsecond targets of a pose; refuses any angle out of range."""
        return {n: self.axis(n).to_qus(getattr(pose, f"{n}_deg"), n) for n in AXIS_NAMES}

    def pose_of(self, positions_qus: dict[str, int]) -> Pose:
        return Pose(**{f"{n}_deg": self.axis(n).to_deg(q) for n, q in positions_qus.items()})


class Gimbal:
    def __init__(self, config: GimbalConfig, servos: ServoController, clock: Clock) -> None:
        self.config = config
        self.servos = servos
        self.clock = clock

    def configure(self) -> None:
        for name in AXIS_NAMES:
            ax = self.config.axis(name)
            self.servos.set_speed(ax.channel, ax.speed)
            self.servos.set_acceleration(ax.channel, ax.acceleration)

    def positions(self) -> dict[str, int]:
        return {n: self.servos.get_position(self.config.axis(n).channel) for n in AXIS_NAMES}

    def command(self, pose: Pose) -> dict[str, int]:
        targets = self.config.targets(pose)  # every angle checked before anything moves
        for name, qus in targets.items():
            self.servos.set_target(self.config.axis(name).channel, qus)
        return targets

    def move(self, pose: Pose, stop: threading.Event | None = None,
             on_poll: Callable[[Pose, bool], None] | None = None, settle: bool = True) -> Pose:
        """Move to ``pose`` and wait until Get Position equals every target, then the settle time."""
        targets = self.command(pose)
        t_end = self.clock.now() + self.config.move_timeout_s
        while True:
            positions = self.positions()
            arrived = positions == targets
            if on_poll is not None:
                on_poll(self.config.pose_of(positions), not arrived)
            if arrived:
                break
            if self.clock.now() > t_end:
                raise DeviceError(
                    f"gimbal did not reach {pose} within {self.config.move_timeout_s} s (positions {positions}, "
                    f"targets {targets}); check the servo power and for a blocked axis."
                )
            if not self.clock.sleep(self.config.poll_s, stop):
                raise DeviceError("move aborted")
        if settle and not self.clock.sleep(self.config.settle_s, stop):
            raise DeviceError("move aborted")
        return self.config.pose_of(targets)

    def home(self) -> None:
        self.servos.go_home()

    def status(self) -> tuple[Pose, list[str]]:
        return self.config.pose_of(self.positions()), self.servos.get_errors()
