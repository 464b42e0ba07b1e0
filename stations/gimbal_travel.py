"""How long the gimbal takes to move: each axis's speed in deg/s from its Maestro speed, the time of a move (the
axes move together), and an order of poses that keeps the travel short."""

from __future__ import annotations

import itertools

from shared.wire.messages import Pose
from stations.gimbal import AXIS_NAMES, GimbalConfig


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
