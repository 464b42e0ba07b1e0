"""Servo motion of the simulated gimbal, stepped at ``step_hz`` on the simulation's clock.

Each Maestro channel ramps its output pulse toward the target at the configured speed limit (0.25 us
per 10 ms; none when 0) within the channel's Min/Max, as the Maestro does. The servo follows the pulse
as an under-damped second-order system with a slew-rate limit (HS-785HB through 2:1: about 1.7 s per
180 deg; HS-645MG: about 0.7 s per 180 deg): it overshoots a little and rings after the pulse reaches
its target, settled to well under 0.001 deg within the gimbal's 0.3 s settle time. Its feedback
potentiometer is not linear: the joint settles at ``cmd + pot(cmd)``, a smooth error of up to
``pot_nonlinearity_deg`` (so a 180 deg rotation really turns 180 +- up to twice that); a worn one
(``servo-wear``) adds ``wear * cmd``, a share of the commanded angle that grows run by run.

Semi-implicit Euler (``angle += dt * rate`` with the new rate): between steps the joint angle is linear
in time, so the fake IMU interpolates it at its own sample times and the rates it derives integrate to
the angle actually turned. Steps only happen up to the clock's present; a command takes effect at the
step the clock has reached when it arrives, so the motion depends on the commands and their simulated
times only, never on who read the devices when.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import Field

from shared.frozen import Frozen
from shared.sensor_model import FloatArray
from stations.clock import Clock
from stations.gimbal import AXIS_NAMES, GimbalConfig

#: A joint this close to its set-point (deg) and this slow (deg/s) is at rest: it is snapped there and
#: the steps until the next command are copies.
_REST_DEG = 1e-7
_REST_DPS = 1e-6


class ServoModel(Frozen):
    slew_dps: float = Field(gt=0)
    natural_hz: float = Field(default=10.0, gt=0)
    #: Damping ratio: under 1 the servo overshoots and rings after the pulse stops.
    damping: float = Field(default=0.6, gt=0)


HS785_2TO1 = ServoModel(slew_dps=180 / 1.7, natural_hz=10.0, damping=0.6)
HS645MG = ServoModel(slew_dps=180 / 0.7, natural_hz=12.0, damping=0.6)


@dataclass(frozen=True)
class PotCurve:
    """Actual minus commanded joint angle (deg) of a servo: first and third harmonics over a turn."""

    first_deg: float = 0.0
    first_phase: float = 0.0
    third_deg: float = 0.0
    third_phase: float = 0.0

    def __call__(self, cmd_deg: float) -> float:
        r = math.radians(cmd_deg)
        return self.first_deg * math.sin(r + self.first_phase) + self.third_deg * math.sin(3 * r + self.third_phase)

    @staticmethod
    def random(rng: np.random.Generator, amplitude_deg: float) -> PotCurve:
        """Peak error at most ``amplitude_deg``: three quarters of it in the first harmonic."""
        p1, p3 = rng.uniform(0, 2 * math.pi, 2)
        return PotCurve(0.75 * amplitude_deg, float(p1), 0.25 * amplitude_deg, float(p3))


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
    name: str
    channel: int
    deg_per_qus: float
    deg_at_zero_qus: float
    servo: ServoModel
    pot: PotCurve
    angle: float
    rate: float = 0.0
    #: An obstruction: the joint cannot pass ``stop_deg`` in direction ``stop_dir`` (+1/-1) this move.
    stop_deg: float | None = None
    stop_dir: float = 0.0
    #: A worn servo's extra turn, relative to the commanded angle from the axis's zero (``servo-wear``).
    wear_rel: float = 0.0

    def commanded_deg(self, qus: float) -> float:
        return self.deg_at_zero_qus + qus * self.deg_per_qus

    def setpoint_deg(self, cmd_deg: float) -> float:
        """Where the joint settles when commanded to ``cmd_deg``: the pot's curve and its wear."""
        return cmd_deg + self.pot(cmd_deg) + self.wear_rel * cmd_deg


@dataclass(frozen=True)
class Stall:
    """``servo-short``: on moves of ``axis`` spanning ``min_span_deg``, the joint stops ``short_deg`` early."""

    axis: str
    short_deg: float
    min_span_deg: float


@dataclass(frozen=True)
class Wobble:
    """``moved-pose``: every visit of the pose with these pulse targets (channel -> quarter-us) swings the
    platform about ``axis`` by ``amplitude_deg`` and back, ``after_s`` after the pulses arrive."""

    targets: dict[int, int]
    axis: str
    amplitude_deg: float
    after_s: float
    duration_s: float
    #: Visits that swing (0: every one).
    visits: int = 0


#: Called on every new target of an axis: (axis name, commanded span in deg).
MoveListener = Callable[[str, float], None]


class GimbalPhysics:
    def __init__(self, clock: Clock, gimbal: GimbalConfig, step_hz: float = 1000.0,
                 servos: dict[str, ServoModel] | None = None, pots: dict[str, PotCurve] | None = None,
                 keep_s: float = 60.0, stalls: tuple[Stall, ...] = (), wobbles: tuple[Wobble, ...] = ()) -> None:
        self.clock = clock
        self.step_hz = step_hz
        self.dt = 1.0 / step_hz
        servos = {"pan": HS785_2TO1, "roll": HS785_2TO1, "tilt": HS645MG} | (servos or {})
        pots = pots or {}
        self._lock = threading.RLock()
        self.channels: dict[int, _Channel] = {}
        self.axes: list[_Axis] = []
        for name in AXIS_NAMES:
            ax = gimbal.axis(name)
            lo, hi = round(ax.min_us * 4), round(ax.max_us * 4)
            home = ax.to_qus(0.0, name) if ax.min_deg <= 0 <= ax.max_deg else lo
            self.channels[ax.channel] = _Channel(lo, hi, home, float(home), float(home))
            dpq = (ax.max_deg - ax.min_deg) / (hi - lo)
            axis = _Axis(name, ax.channel, dpq, ax.min_deg - lo * dpq, servos[name], pots.get(name, PotCurve()), 0.0)
            axis.angle = axis.setpoint_deg(axis.commanded_deg(home))
            self.axes.append(axis)
        self._stalls = {s.axis: s for s in stalls}
        self._wobbles = wobbles
        self._wobble_pending: Wobble | None = None
        self._wobble_at: tuple[Wobble, float] | None = None  # the wobble under way and its start time
        self._wobble_visits: dict[int, int] = {}
        self.move_listeners: list[MoveListener] = []
        self.step_index = 0
        self._rest = False
        self._keep = max(int(keep_s * step_hz), 16)
        self._hist = np.empty((2 * self._keep, 3))
        self._hist_first = 0  # absolute step index of row 0
        self._hist_n = 0
        self._record()

    # -- stepping ------------------------------------------------------------------------------------
    def _append(self, row: tuple[float, float, float], count: int = 1) -> None:
        """Add ``count`` steps at ``row``; only the last ``keep`` steps are sure to stay."""
        if count > self._keep:  # a long still stretch: only its end can still be asked for
            self._hist_first += self._hist_n + count - self._keep
            self._hist_n = 0
            count = self._keep
        if self._hist_n + count > len(self._hist):
            drop = self._hist_n + count - self._keep
            self._hist[: self._hist_n - drop] = self._hist[drop: self._hist_n]
            self._hist_first += drop
            self._hist_n -= drop
        self._hist[self._hist_n: self._hist_n + count] = row
        self._hist_n += count

    def _wobble_deg(self, axis: str) -> float:
        if self._wobble_at is None or self._wobble_at[0].axis != axis:
            return 0.0
        w, start = self._wobble_at
        x = (self.step_index * self.dt - start) / w.duration_s
        return w.amplitude_deg * math.sin(math.pi * x) ** 2 if 0.0 <= x <= 1.0 else 0.0

    def _record(self) -> None:
        a = self.axes
        self._append((a[0].angle + self._wobble_deg(a[0].name), a[1].angle + self._wobble_deg(a[1].name),
                      a[2].angle + self._wobble_deg(a[2].name)))

    def _step(self) -> None:
        dt = self.dt
        arrived = True
        for ch in self.channels.values():
            if ch.out != ch.target:
                limit = ch.speed * dt / 0.010 if ch.speed else math.inf  # speed: 0.25 us per 10 ms
                if abs(ch.target - ch.out) <= limit:
                    ch.out = ch.target
                else:
                    ch.out += limit if ch.target > ch.out else -limit
                    arrived = False
        rest = arrived
        for ax in self.axes:
            setpoint = ax.setpoint_deg(ax.commanded_deg(self.channels[ax.channel].out))
            wn = 2 * math.pi * ax.servo.natural_hz
            acc = wn * wn * (setpoint - ax.angle) - 2 * ax.servo.damping * wn * ax.rate
            ax.rate = max(-ax.servo.slew_dps, min(ax.servo.slew_dps, ax.rate + dt * acc))
            ax.angle += dt * ax.rate
            if ax.stop_deg is not None and (ax.angle - ax.stop_deg) * ax.stop_dir >= 0:
                ax.angle, ax.rate = ax.stop_deg, 0.0  # stalled against the obstruction: a fixed point
            elif abs(setpoint - ax.angle) < _REST_DEG and abs(ax.rate) < _REST_DPS:
                ax.angle, ax.rate = setpoint, 0.0
            else:
                rest = False
        self.step_index += 1
        t = self.step_index * dt
        if self._wobble_pending is not None and arrived:
            w = self._wobble_pending
            self._wobble_visits[id(w)] = self._wobble_visits.get(id(w), 0) + 1
            if not w.visits or self._wobble_visits[id(w)] <= w.visits:
                self._wobble_at = (w, t + w.after_s)
            self._wobble_pending = None
        if self._wobble_at is not None:
            w, start = self._wobble_at
            if t > start + w.duration_s:
                self._wobble_at = None
            else:
                rest = False
        self._rest = rest and self._wobble_pending is None
        self._record()

    def _advance_locked(self) -> int:
        due = math.floor(self.clock.now() * self.step_hz + 1e-6)
        while self.step_index < due:
            if self._rest:  # nothing moves until the next command: copy the last row
                row = self._hist[self._hist_n - 1]
                self._append((float(row[0]), float(row[1]), float(row[2])), due - self.step_index)
                self.step_index = due
                break
            self._step()
        return self.step_index

    def advance(self) -> int:
        """Step up to the clock's present; returns the index of the newest step."""
        with self._lock:
            return self._advance_locked()

    # -- what the IMUs see -----------------------------------------------------------------------------
    def present_s(self) -> float:
        """Time of the newest step, after stepping up to the clock's present."""
        with self._lock:
            return self._advance_locked() * self.dt

    def history_start_s(self) -> float:
        """The oldest time still kept (minus infinity while nothing was dropped)."""
        with self._lock:
            return self._hist_first * self.dt if self._hist_first else -math.inf

    def angles_at(self, times_s: npt.ArrayLike) -> FloatArray:
        """Joint angles (n, 3: pan, roll, tilt, deg) at the given times, linear between steps; times before
        the kept history or after the newest step get its first or last row."""
        with self._lock:
            pos = np.asarray(times_s, dtype=float) * self.step_hz - self._hist_first
            last = self._hist_n - 1
            j = np.clip(np.floor(pos), 0, last).astype(np.int64)
            frac = np.clip(pos - j, 0.0, 1.0)[:, None]
            j1 = np.minimum(j + 1, last)
            h = self._hist
            return np.asarray(h[j] + frac * (h[j1] - h[j]), dtype=float)

    # -- Maestro-side state, used by the fake Maestro ---------------------------------------------------
    def set_target(self, channel: int, qus: int) -> None:
        with self._lock:
            self._advance_locked()  # the command acts from the present step on
            ch = self.channels.get(channel)
            if ch is None or qus == 0:  # 0 means "stop pulses": the servo holds where it is
                return
            new = float(min(max(qus, ch.min_qus), ch.max_qus))  # the Maestro clamps silently
            if new == ch.target:
                self._arm_wobble()
                return
            ax = next(a for a in self.axes if a.channel == channel)
            span = abs(ax.commanded_deg(new) - ax.commanded_deg(ch.target))
            ch.target = new
            if not ch.speed:
                ch.out = new  # no speed limit: the Maestro's pulse jumps at once
            self._rest = False
            ax.stop_deg = None
            stall = self._stalls.get(ax.name)
            if stall is not None and span >= stall.min_span_deg:
                goal = ax.setpoint_deg(ax.commanded_deg(new))
                ax.stop_dir = 1.0 if goal > ax.angle else -1.0
                ax.stop_deg = goal - ax.stop_dir * stall.short_deg
            self._wobble_at = None  # the gimbal leaves: a swing under way ends with the visit
            self._arm_wobble()
            for listener in self.move_listeners:
                listener(ax.name, span)

    def _arm_wobble(self) -> None:
        """A wobble is pending while the targets are its pose's (from one Set Target to the next)."""
        targets = {c: round(ch.target) for c, ch in self.channels.items()}
        self._wobble_pending = next(
            (w for w in self._wobbles if all(targets.get(c) == q for c, q in w.targets.items())), None)
        if self._wobble_pending is not None:
            self._rest = False

    def set_wear(self, axis: str, wear_rel: float) -> None:
        """A worn servo on ``axis`` from now on: its joint settles ``wear_rel`` times the commanded angle further
        from the axis's zero (between runs, the gimbal at home: nothing moves at zero)."""
        with self._lock:
            self._advance_locked()
            next(a for a in self.axes if a.name == axis).wear_rel = wear_rel
            self._rest = False  # a joint away from zero follows its new set-point

    def set_speed(self, channel: int, speed: int) -> None:
        with self._lock:
            self._advance_locked()
            if channel in self.channels:
                self.channels[channel].speed = speed

    def set_acceleration(self, channel: int, acceleration: int) -> None:
        with self._lock:
            self._advance_locked()
            if channel in self.channels:
                self.channels[channel].acceleration = acceleration

    def position(self, channel: int) -> int:
        with self._lock:
            self._advance_locked()
            ch = self.channels.get(channel)
            return round(ch.out) if ch is not None else 0

    def moving(self) -> bool:
        with self._lock:
            self._advance_locked()
            return any(round(c.out) != round(c.target) for c in self.channels.values())

    def go_home(self) -> None:
        with self._lock:
            self._advance_locked()
        for channel, ch in self.channels.items():
            self.set_target(channel, ch.home_qus)

    def joint_deg(self, name: str) -> float:
        """The joint's actual angle now (deg), as the platform sits."""
        with self._lock:
            self._advance_locked()
            return float(self._hist[self._hist_n - 1][AXIS_NAMES.index(name)])
