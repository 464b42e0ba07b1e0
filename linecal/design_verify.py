"""The verification poses of a designed routine: the shortest run of poses the fit does not use, from where the
fit ends, each move turning one gimbal axis (as ``VerifyPhase`` wants: the gyro's integral over a move is
checked against its rotation), every axis once where there are moves enough, so that each of the gyro's axes
is checked on a turn."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import numpy as np

from linecal.design_travel import Angles, Travel
from shared.kinematics import sensor_to_world

#: Offsets (deg) of the first verification pose from where the fit ends, on each axis.
FIRST_OFFSETS_DEG = (0.0, -15.0, 15.0, -30.0, 30.0)
#: The moves' sizes, as multiples of the least one.
MOVE_MULTIPLES = (1.0, 4 / 3, 2.0)
_AXES = ("pan", "roll", "tilt")


def choose_verification(travel: Travel, last: Angles, fit: Sequence[Angles], count: int, move_deg: float,
                        separation_deg: float, dwell_s: float) -> list[Angles]:
    """``count`` poses (module doc), each at least ``separation_deg`` from every pose of ``fit``, the moves at
    least ``move_deg``; the least time from ``last`` through them (their moves wait the whole settle, as the
    agent's verification does, and each pose its dwell)."""
    gimbal = travel.gimbal
    fit_R = np.array([sensor_to_world(*p, np.eye(3)) for p in fit])
    ranges = {n: (gimbal.axis(n).low_deg, gimbal.axis(n).high_deg) for n in _AXES}

    @functools.cache
    def usable(p: Angles) -> bool:
        if not all(ranges[n][0] <= v <= ranges[n][1] for n, v in zip(_AXES, p, strict=True)):
            return False
        R = sensor_to_world(*p, np.eye(3))
        cos = (np.einsum("ij,nij->n", R, fit_R) - 1.0) / 2.0
        return bool(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min() >= separation_deg)

    @functools.cache
    def move_s(a: Angles, b: Angles) -> float:
        return travel.loose_move_s(a, b)

    deltas = sorted({s * m * move_deg for m in MOVE_MULTIPLES for s in (-1.0, 1.0)}, key=abs)
    moves = count - 1
    orders = list(itertools.permutations(range(3), min(moves, 3)))
    best: tuple[float, list[Angles]] | None = None

    def extend(path: list[Angles], axes: Sequence[int], t: float) -> None:
        nonlocal best
        if best is not None and t >= best[0]:
            return
        if len(path) == count:
            best = (t, list(path))
            return
        k = axes[(len(path) - 1) % len(axes)]
        for d in deltas:
            nxt = list(path[-1])
            nxt[k] += d
            p: Angles = (nxt[0], nxt[1], nxt[2])
            if usable(p) and p not in path:
                extend([*path, p], axes, t + move_s(path[-1], p) + dwell_s)

    firsts = [(last[0] + a, last[1] + b, last[2] + c) for a, b, c in itertools.product(FIRST_OFFSETS_DEG, repeat=3)]
    for first in sorted(firsts, key=lambda p: move_s(last, p)):
        t0 = move_s(last, first) + dwell_s
        if best is not None and t0 >= best[0]:
            break
        if not usable(first):
            continue
        for axes in orders:
            extend([first], axes, t0)
    if best is None:
        raise ValueError(f"no {count} verification poses clear of the fit's poses by {separation_deg:g} deg near "
                         f"{last}; lower verify_separation_deg or verify_move_deg")
    return best[1]
