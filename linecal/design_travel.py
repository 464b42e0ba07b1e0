"""The travel of a routine being designed: every move's time from the servos' own timing, and the order of the
routine's poses and rotations that keeps the cycle short.

A routine is a route from the home pose through *nodes*: a static pose (moved to, settled, its dwell) or a
rotation (moved to its start, the still window, the rotation at its own speed, the still window at its end).
A move costs what ``plan_routine`` charges for it (``stations/gimbal_travel.py``): the slowest axis's pulse
ramp, half a Maestro poll and the settle; with settle detection the settle is the servos' lag and ring-down in
whole detection windows plus one, except for the run's first move and the moves of a rotation, which wait the
whole ceiling (the agent does: eq. 7 integrates the rotation segment alone). A rotation may run either way.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from shared.sensor_model import FloatArray
from shared.wire.messages import Pose
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import ServoTiming, detected_settle_s, pulse_ramp_matrix, pulse_ramp_s
from stations.routine import SettleDetection

Angles = tuple[float, float, float]  # pan, roll, tilt (deg)
SensorAxis = Literal["x", "y", "z"]
GimbalAxis = Literal["pan", "roll", "tilt"]
HOME: Angles = (0.0, 0.0, 0.0)


def pose_of(a: Angles) -> Pose:
    return Pose(pan_deg=a[0], roll_deg=a[1], tilt_deg=a[2])


@dataclass(frozen=True)
class Spin:
    """A gyro rotation of the design: sensor ``axis`` turned by ``gimbal_axis`` from pose ``start`` to ``end``
    (indices of the travel's poses) at Maestro ``speed`` (None: the axis's own), ``move_s`` long (its ramp,
    half a poll and the whole settle)."""

    axis: SensorAxis
    gimbal_axis: GimbalAxis
    start: int
    end: int
    speed: int | None
    move_s: float

    def flipped(self) -> Spin:
        return replace(self, start=self.end, end=self.start)


@dataclass(frozen=True)
class Still:
    """A static pose of the design (an index of the travel's poses)."""

    pose: int


Node = Spin | Still


def entry(n: Node) -> int:
    return n.start if isinstance(n, Spin) else n.pose


def exit_(n: Node) -> int:
    return n.end if isinstance(n, Spin) else n.pose


@dataclass(frozen=True)
class Timing:
    """A structure's times: one dwell for every static pose, each rotation's still window (by axis)."""

    dwell_s: float
    still_s: tuple[tuple[str, float], ...]

    def still(self, axis: str) -> float:
        return dict(self.still_s)[axis]

    def with_still(self, axis: str, seconds: float) -> Timing:
        return replace(self, still_s=tuple((a, seconds if a == axis else s) for a, s in self.still_s))

    def dwells_s(self, nodes: Sequence[Node]) -> float:
        """Every dwell and still window of the route."""
        return (sum(self.dwell_s for n in nodes if isinstance(n, Still))
                + sum(2 * self.still(n.axis) for n in nodes if isinstance(n, Spin)))


class Travel:
    """The move times between every pair of ``poses`` (P, 3): ``to_settled`` with settle detection after a
    still reference, ``to_whole`` waiting the whole settle ceiling; index 0 is the home pose."""

    def __init__(self, gimbal: GimbalConfig, servos: ServoTiming | None, settle: SettleDetection,
                 poses: Sequence[Angles]) -> None:
        self.gimbal, self.servos, self.settle = gimbal, servos, settle
        self.poses: list[Angles] = list(poses)
        if not self.poses or self.poses[0] != HOME:
            raise ValueError("the travel's first pose is the home pose, where every run starts")
        self.index = {p: i for i, p in enumerate(self.poses)}
        self.ceiling_s = gimbal.settle_s if settle.ceiling_s is None else settle.ceiling_s
        P = np.asarray(self.poses, dtype=float)
        ramp, lag = pulse_ramp_matrix(gimbal, P, P, servos)
        ring = servos.ring_s if servos else 0.0
        windows = np.ceil((lag + ring) / settle.window_s - 1e-9) + 1
        extra = ramp + gimbal.poll_s / 2
        self.to_settled: FloatArray = extra + np.minimum(self.ceiling_s, windows * settle.window_s)
        self.to_whole: FloatArray = extra + self.ceiling_s

    def spin(self, axis: SensorAxis, gimbal_axis: GimbalAxis, start: Angles, end: Angles, speed: int | None) -> Spin:
        ramp, _ = pulse_ramp_s(self.gimbal, pose_of(start), pose_of(end), self.servos,
                               None if speed is None else {gimbal_axis: speed})
        return Spin(axis, gimbal_axis, self.index[start], self.index[end], speed,
                    ramp + self.gimbal.poll_s / 2 + self.ceiling_s)

    def leg_s(self, a: int, b: Node, first: bool) -> float:
        """The move from pose ``a`` to node ``b``'s entry."""
        whole = first or isinstance(b, Spin)
        return float((self.to_whole if whole else self.to_settled)[a, entry(b)])

    def moves_s(self, nodes: Sequence[Node]) -> float:
        """Every move along the route, the rotations' own moves included."""
        here, t = 0, 0.0
        for k, n in enumerate(nodes):
            t += self.leg_s(here, n, k == 0) + (n.move_s if isinstance(n, Spin) else 0.0)
            here = exit_(n)
        return t

    def loose_move_s(self, a: Angles, b: Angles) -> float:
        """A move between any two poses (off the travel's grid too) waiting the whole ceiling, as the
        verification's moves do."""
        ramp, _ = pulse_ramp_s(self.gimbal, pose_of(a), pose_of(b), self.servos)
        return ramp + self.gimbal.poll_s / 2 + self.ceiling_s

    def settled_move_s(self, a: Angles, b: Angles) -> float:
        """A move between any two poses with settle detection (after a still reference)."""
        ramp, lag = pulse_ramp_s(self.gimbal, pose_of(a), pose_of(b), self.servos)
        ring = self.servos.ring_s if self.servos else 0.0
        return ramp + self.gimbal.poll_s / 2 + detected_settle_s(self.settle.window_s, self.ceiling_s, lag + ring)

    def insertion_s(self, nodes: Sequence[Node], candidates: np.ndarray) -> tuple[FloatArray, np.ndarray]:
        """For static poses ``candidates`` (indices, C): the least added move time of putting each into the
        route, and the position (before node k; len(nodes): at the end) where it is least."""
        c = np.asarray(candidates, dtype=int)
        best = np.full(len(c), np.inf)
        where = np.zeros(len(c), dtype=int)
        here = 0
        for k in range(len(nodes) + 1):
            into = (self.to_whole if k == 0 else self.to_settled)[here, c]
            if k < len(nodes):
                nxt = nodes[k]
                after = (self.to_whole if isinstance(nxt, Spin) else self.to_settled)[c, entry(nxt)]
                added = into + after - self.leg_s(here, nxt, k == 0)
                here = exit_(nxt)
            else:
                added = into
            better = added < best
            best[better], where[better] = added[better], k
        return best, where


def improve_route(travel: Travel, nodes: list[Node]) -> list[Node]:
    """Local search on the route's move time: every node moved to its best place (a rotation either way
    round), and every stretch of the route reversed (its rotations turned round), while that shortens it."""
    best = list(nodes)
    cost = travel.moves_s(best)
    improved = True
    while improved:
        improved = False
        for i in range(len(best)):
            rest = best[:i] + best[i + 1:]
            node = best[i]
            ways: list[Node] = [node, node.flipped()] if isinstance(node, Spin) else [node]
            for k, way in itertools.product(range(len(rest) + 1), ways):
                trial = [*rest[:k], way, *rest[k:]]
                t = travel.moves_s(trial)
                if t < cost - 1e-9:
                    best, cost, improved = trial, t, True
        for i, j in itertools.combinations(range(len(best) + 1), 2):
            if j - i < 2:
                continue
            stretch: list[Node] = [n.flipped() if isinstance(n, Spin) else n for n in reversed(best[i:j])]
            trial = best[:i] + stretch + best[j:]
            t = travel.moves_s(trial)
            if t < cost - 1e-9:
                best, cost, improved = trial, t, True
    return best
