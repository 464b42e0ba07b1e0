"""Servo motion of the simulated gimbal, stepped at the IMU sample period.

Each Maestro channel ramps its output pulse toward the target at the configured speed limit (0.25 us
per 10 ms; none when 0) within the channel's Min/Max, as the Maestro does. The servo follows the pulse
as an over-damped second-order system with a slew-rate limit (HS-785HB through 2:1: about 1.7 s per
180 deg; HS-645MG: about 0.7 s per 180 deg). Semi-implicit Euler: ``angle += dt * rate`` with the new
rate, so the rates the IMU reports integrate exactly to the angle travelled.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from stations.clock import Clock
from stations.gimbal import AXIS_NAMES, GimbalConfig


class ServoModel(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    slew_dps: float = Field(gt=0)
    natural_hz: float = Field(default=6.0, gt=0)
    damping: float = Field(default=1.2, ge=1.0)  # over-damped


HS785_2TO1 = ServoModel(slew_dps=180 / 1.7)
HS645MG = ServoModel(slew_dps=180 / 0.7)


@dataclass
class _Channel:
    min_qus: int
    max_qus: int
    home_qus: int
    target: float
    out: float
    speed: int = 0
    acceleration: int = 0


@dataclass
class _Axis:
    channel: int
    deg_per_qus: float
    deg_at_zero_qus: float
    servo: ServoModel
    angle: float
    rate: float = 0.0


@dataclass
class History:
    """Joint angles and rates after every step, with absolute step indices."""

    first: int = 0
    angles: list[tuple[float, float, float]] = field(default_factory=list)
    rates: list[tuple[float, float, float]] = field(default_factory=list)


class GimbalPhysics:
    def __init__(self, clock: Clock, gimbal: GimbalConfig, rate_hz: float,
                 servos: dict[str, ServoModel] | None = None, keep_s: float = 120.0) -> None:
        self.clock = clock
        self.dt = 1.0 / rate_hz
        self.rate_hz = rate_hz
        servos = servos or {"pan": HS785_2TO1, "roll": HS785_2TO1, "tilt": HS645MG}
        self._lock = threading.Lock()
        self.channels: dict[int, _Channel] = {}
        self.axes: list[_Axis] = []
        for name in AXIS_NAMES:
            ax = gimbal.axis(name)
            lo, hi = round(ax.min_us * 4), round(ax.max_us * 4)
            home = ax.to_qus(0.0, name) if ax.min_deg <= 0 <= ax.max_deg else lo
            self.channels[ax.channel] = _Channel(lo, hi, home, float(home), float(home))
            dpq = (ax.max_deg - ax.min_deg) / (hi - lo)
            self.axes.append(_Axis(ax.channel, dpq, ax.min_deg - lo * dpq, servos[name], ax.to_deg(home)))
        self.step_index = 0
        self.history = History()
        self._keep = int(keep_s * rate_hz)
        self._record()

    def _record(self) -> None:
        h = self.history
        h.angles.append((self.axes[0].angle, self.axes[1].angle, self.axes[2].angle))
        h.rates.append((self.axes[0].rate, self.axes[1].rate, self.axes[2].rate))
        if len(h.angles) > 2 * self._keep:
            drop = len(h.angles) - self._keep
            del h.angles[:drop], h.rates[:drop]
            h.first += drop

    def _step(self) -> None:
        dt = self.dt
        for ch in self.channels.values():
            if ch.speed == 0:
                ch.out = ch.target
            else:
                limit = ch.speed * dt / 0.010
                ch.out += max(-limit, min(limit, ch.target - ch.out))
        for ax in self.axes:
            cmd = ax.deg_at_zero_qus + self.channels[ax.channel].out * ax.deg_per_qus
            wn = 2 * math.pi * ax.servo.natural_hz
            acc = wn * wn * (cmd - ax.angle) - 2 * ax.servo.damping * wn * ax.rate
            ax.rate = max(-ax.servo.slew_dps, min(ax.servo.slew_dps, ax.rate + dt * acc))
            ax.angle += dt * ax.rate
        self.step_index += 1
        self._record()

    def advance(self) -> int:
        """Step up to the clock's present; returns the index of the newest step."""
        with self._lock:
            due = int(self.clock.now() * self.rate_hz)
            while self.step_index < due:
                self._step()
            return self.step_index

    def window(self, first: int, end: int) -> tuple[int, np.ndarray, np.ndarray]:
        """Angles and rates (n, 3) of steps ``first .. end-1`` (deg, deg/s: pan, roll, tilt), and the index of
        the first step returned: later than ``first`` when those steps are no longer kept (a reader that fell
        that far behind sees a gap, as with a real device whose buffer overflowed)."""
        self.advance()
        with self._lock:
            h = self.history
            lo = max(first, h.first) - h.first
            hi = min(end, h.first + len(h.angles)) - h.first
            return (h.first + lo, np.asarray(h.angles[lo:hi], dtype=float),
                    np.asarray(h.rates[lo:hi], dtype=float))

    # Maestro-side state, used by the fake Maestro -------------------------------------------------
    def set_target(self, channel: int, qus: int) -> None:
        with self._lock:
            ch = self.channels.get(channel)
            if ch is not None and qus != 0:  # 0 means "stop pulses": the servo holds where it is
                ch.target = float(min(max(qus, ch.min_qus), ch.max_qus))  # the Maestro clamps silently

    def set_speed(self, channel: int, speed: int) -> None:
        with self._lock:
            if channel in self.channels:
                self.channels[channel].speed = speed

    def set_acceleration(self, channel: int, acceleration: int) -> None:
        with self._lock:
            if channel in self.channels:
                self.channels[channel].acceleration = acceleration

    def position(self, channel: int) -> int:
        self.advance()
        with self._lock:
            ch = self.channels.get(channel)
            return round(ch.out) if ch is not None else 0

    def moving(self) -> bool:
        self.advance()
        with self._lock:
            return any(round(c.out) != round(c.target) for c in self.channels.values())

    def go_home(self) -> None:
        with self._lock:
            for ch in self.channels.values():
                ch.target = float(ch.home_qus)
