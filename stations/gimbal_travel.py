"""How long the gimbal takes to move: each axis's speed in deg/s from its Maestro speed, the time of a move (the
axes move together), with the servos' own slew rates and ring-down where known and the settle after it, and an
order of poses that keeps the travel short."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from shared.sensor_model import FloatArray
from shared.wire.messages import Pose
from stations.gimbal import AXIS_NAMES, GimbalConfig

#: A move of an axis without a speed limit and without a known servo slew rate: a guess.
UNLIMITED_MOVE_S = 0.2


@dataclass(frozen=True)
class ServoTiming:
    """What the estimate knows of the servos beyond the Maestro's speed limits: each axis's top slew rate
    (deg/s; a Maestro ramp faster than the servo does not make the move faster for the unit, though the
    agent, which waits on the Maestro's pulse, moves on) and how long a servo rings after a move (s), for
    settle detection."""

    slew_dps: dict[str, float]
    ring_s: float = 0.0


def pulse_ramp_s(gimbal: GimbalConfig, a: Pose, b: Pose, servos: ServoTiming | None = None,
                 speeds: dict[str, int] | None = None) -> tuple[float, float]:
    """A move from ``a`` to ``b`` as the agent sees it: how long until every axis's pulse has reached its
    target (the slowest axis's ramp at its Maestro speed, or ``speeds`` for some axes; an axis without a speed
    limit at its servo's slew rate, else a guess), and how long the slowest servo then lags behind its
    pulse (a ramp faster than the servo's slew)."""
    times, lag = [0.0], 0.0
    for n in AXIS_NAMES:
        d = abs(getattr(b, f"{n}_deg") - getattr(a, f"{n}_deg"))
        if not d:
            continue
        speed = (speeds or {}).get(n, gimbal.axis(n).speed)
        slew = servos.slew_dps.get(n) if servos else None
        if speed:
            ramp = d / speed_dps(gimbal, n, speed)
            times.append(ramp)
            if slew:  # a servo slower than the pulse's ramp arrives after it
                lag = max(lag, d / slew - ramp)
        else:
            times.append(d / slew if slew else UNLIMITED_MOVE_S)
    return max(times), lag


def pulse_ramp_matrix(gimbal: GimbalConfig, a: FloatArray, b: FloatArray,
                      servos: ServoTiming | None = None) -> tuple[FloatArray, FloatArray]:
    """``pulse_ramp_s`` for every pair of poses at once, at the configured speeds: ``a`` (A, 3) and ``b`` (B, 3)
    as (pan, roll, tilt) in degrees give the ramps and the lags, (A, B) each."""
    d = np.abs(np.asarray(b, dtype=float)[None, :, :] - np.asarray(a, dtype=float)[:, None, :])
    ramp = np.zeros(d.shape[:2])
    lag = np.zeros(d.shape[:2])
    for k, n in enumerate(AXIS_NAMES):
        speed = gimbal.axis(n).speed
        slew = servos.slew_dps.get(n) if servos else None
        if speed:
            axis_ramp = d[..., k] / speed_dps(gimbal, n, speed)
            if slew:
                lag = np.maximum(lag, d[..., k] / slew - axis_ramp)
        else:
            axis_ramp = d[..., k] / slew if slew else np.where(d[..., k] > 0, UNLIMITED_MOVE_S, 0.0)
        ramp = np.maximum(ramp, axis_ramp)
    return ramp, lag


def detected_settle_s(window_s: float, ceiling_s: float, calm_s: float) -> float:
    """Settle detection waits in windows of ``window_s`` from the pulses' arrival; the first window that
    starts once the servos are calm (``calm_s`` later) passes, at most the ceiling."""
    windows = math.ceil(calm_s / window_s - 1e-9) + 1
    return min(ceiling_s, windows * window_s)


def top_speed(gimbal: GimbalConfig, name: str, servos: ServoTiming | None) -> int:
    """The Maestro speed at which an axis's pulse ramps as fast as its servo slews (the configured speed when
    that is as fast already, or when the slew rate is not known): a rotation gains nothing from a faster pulse."""
    configured = gimbal.axis(name).speed
    slew = servos.slew_dps.get(name) if servos else None
    if not slew or not configured:
        return configured
    return max(configured, math.ceil(slew / speed_dps(gimbal, name, 1) - 1e-9))


def axis_dps(gimbal: GimbalConfig, name: str) -> float | None:
    ax = gimbal.axis(name)
    if ax.speed == 0:
        return None
    return speed_dps(gimbal, name, ax.speed)


def speed_dps(gimbal: GimbalConfig, name: str, speed: int) -> float:
    """How fast the Maestro ramps an axis's pulse at ``speed`` (0.25 us per 10 ms), in deg/s."""
    us_per_s = speed * 0.25 / 0.010
    return us_per_s * abs(gimbal.axis(name).deg_per_us)  # a reversed axis turns as fast


def move_time_s(gimbal: GimbalConfig, a: Pose, b: Pose) -> float:
    """How long the gimbal takes from ``a`` to ``b``: the slowest axis at its configured speed (the axes move
    together); an axis without a speed limit counts 0.2 s for any move (its servo's own slew rate)."""
    times = [0.0]
    for n in AXIS_NAMES:
        d = abs(getattr(b, f"{n}_deg") - getattr(a, f"{n}_deg"))
        dps = axis_dps(gimbal, n)
        times.append(d / dps if dps else (0.2 if d else 0.0))
    return max(times)


def order_for_travel(poses: list[Pose], gimbal: GimbalConfig, start: Pose | None = None) -> list[Pose]:
    """``poses`` in an order that keeps the total move time from ``start`` (the home pose by default)
    short: nearest neighbour by move time, then 2-opt (reversing a stretch of the path while that
    shortens it). The path is open: it ends at the last pose."""
    here = start if start is not None else Pose()
    todo = list(poses)
    path: list[Pose] = []
    while todo:
        nxt = min(todo, key=lambda p: move_time_s(gimbal, path[-1] if path else here, p))
        todo.remove(nxt)
        path.append(nxt)
    nodes = [here, *path]

    def cost(i: int, j: int) -> float:
        return move_time_s(gimbal, nodes[i], nodes[j])

    improved = True
    while improved:
        improved = False
        for i in range(len(nodes) - 2):
            for j in range(i + 2, len(nodes)):
                # reversing nodes[i+1..j] swaps edges (i, i+1) and (j, j+1) for (i, j) and (i+1, j+1)
                old = cost(i, i + 1) + (cost(j, j + 1) if j + 1 < len(nodes) else 0.0)
                new = cost(i, j) + (cost(i + 1, j + 1) if j + 1 < len(nodes) else 0.0)
                if new < old - 1e-9:
                    nodes[i + 1: j + 1] = nodes[i + 1: j + 1][::-1]
                    improved = True
    return nodes[1:]


def travel_s(poses: list[Pose], gimbal: GimbalConfig, start: Pose | None = None) -> float:
    """Total move time along ``poses`` from ``start`` (the home pose by default)."""
    nodes = [start if start is not None else Pose(), *poses]
    return sum(move_time_s(gimbal, a, b) for a, b in itertools.pairwise(nodes))
