"""Statistical process control of the rig: an individuals chart's limits and the four Western Electric rules.

Pure functions on plain numbers; ``charts.py`` feeds them a station's rig checks run by run.

**Limits.** An individuals (X) chart: one value per run, the centre line the mean of the baseline's values
and sigma the average moving range of the baseline divided by d2 = 1.128 (the expected range of two normal
values in sigmas). The moving range sees the run-to-run scatter only, not a slow trend or a shift inside
the baseline, which the plain standard deviation would take for noise and widen the limits with.

**Rules** (Western Electric, 1956), each judged on the values after the baseline, in sigmas from the centre
line (``z``); a rule fires at the value that completes its pattern, and that value is one of the pattern's:

1. one value beyond 3 sigma;
2. two of three values in a row beyond 2 sigma on the same side;
3. four of five values in a row beyond 1 sigma on the same side;
4. eight values in a row on the same side of the centre line.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import accumulate, pairwise

#: d2 of a moving range of two values: its expected value is d2 sigma for normal data.
D2 = 1.128
#: The Western Electric rules by number, as the console names them.
RULES: dict[int, str] = {
    1: "1 point beyond 3 sigma",
    2: "2 of 3 beyond 2 sigma, same side",
    3: "4 of 5 beyond 1 sigma, same side",
    4: "8 in a row on one side",
}


@dataclass(frozen=True)
class Limits:
    """An individuals chart's centre line and sigma; the control limits are ``centre +- 3 sigma``."""

    centre: float
    sigma: float

    def line(self, k: float) -> float:
        """The line ``k`` sigmas from the centre (``line(3)`` is the upper control limit)."""
        return self.centre + k * self.sigma

    @property
    def ucl(self) -> float:
        return self.line(3.0)

    @property
    def lcl(self) -> float:
        return self.line(-3.0)


@dataclass(frozen=True)
class Signal:
    """A rule that fired: at value ``index`` (which completes its pattern), on ``side`` (+1 above the centre
    line, -1 below), over the values ``points`` (indexes, the pattern's window)."""

    rule: int
    index: int
    side: int
    points: tuple[int, ...]

    @property
    def name(self) -> str:
        return RULES[self.rule]


def moving_ranges(values: Sequence[float]) -> list[float]:
    return [abs(b - a) for a, b in pairwise(values)]


def individuals_limits(baseline: Sequence[float]) -> Limits | None:
    """The limits from a baseline of values in run order; None with fewer than 2 values (no moving range)."""
    if len(baseline) < 2:
        return None
    ranges = moving_ranges(baseline)
    return Limits(centre=math.fsum(baseline) / len(baseline), sigma=math.fsum(ranges) / len(ranges) / D2)


def z_scores(values: Sequence[float], limits: Limits) -> list[float]:
    """Each value's distance from the centre line in sigmas (the limits' sigma must be above 0)."""
    return [(v - limits.centre) / limits.sigma for v in values]


def _side(z: float, beyond: float) -> int:
    """+1 or -1 for a value beyond ``beyond`` sigma above or below the centre line, 0 for one within."""
    return 1 if z > beyond else (-1 if z < -beyond else 0)


def _k_of_n(z: Sequence[float], rule: int, k: int, n: int, beyond: float) -> list[Signal]:
    """``k`` of ``n`` values in a row beyond ``beyond`` sigma on one side; the value completing it is one. The
    first values judged have fewer than ``n`` before them: ``k`` of those are as many."""
    sides = [_side(v, beyond) for v in z]
    # counts[side][i]: values beyond on that side among the first i (a window's count in two look-ups)
    counts = {s: list(accumulate((x == s for x in sides), initial=0)) for s in (1, -1)}
    out = []
    for i, side in enumerate(sides):
        if side == 0:
            continue
        first = max(0, i - n + 1)
        if counts[side][i + 1] - counts[side][first] >= k:
            out.append(Signal(rule, i, side, tuple(range(first, i + 1))))
    return out


def beyond_3_sigma(z: Sequence[float]) -> list[Signal]:
    """Rule 1: one value beyond 3 sigma."""
    return _k_of_n(z, 1, 1, 1, 3.0)


def two_of_three_beyond_2_sigma(z: Sequence[float]) -> list[Signal]:
    """Rule 2: two of three values in a row beyond 2 sigma on the same side."""
    return _k_of_n(z, 2, 2, 3, 2.0)


def four_of_five_beyond_1_sigma(z: Sequence[float]) -> list[Signal]:
    """Rule 3: four of five values in a row beyond 1 sigma on the same side."""
    return _k_of_n(z, 3, 4, 5, 1.0)


def eight_on_one_side(z: Sequence[float]) -> list[Signal]:
    """Rule 4: eight values in a row on the same side of the centre line (one on it breaks the run)."""
    return _k_of_n(z, 4, 8, 8, 0.0)


RULE_TESTS: tuple[Callable[[Sequence[float]], list[Signal]], ...] = (
    beyond_3_sigma, two_of_three_beyond_2_sigma, four_of_five_beyond_1_sigma, eight_on_one_side)


def western_electric(z: Sequence[float]) -> list[Signal]:
    """Every rule that fires on the values ``z`` (in sigmas from the centre line), by value, then rule."""
    return sorted((s for test in RULE_TESTS for s in test(z)), key=lambda s: (s.index, s.rule))
