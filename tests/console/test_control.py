"""The individuals chart's limits and the four Western Electric rules, on series made to fire exactly one rule, on
series that just miss, and on in-control normal data against each rule's exact rate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from linecal.console.control import (
    D2,
    RULES,
    Limits,
    beyond_3_sigma,
    eight_on_one_side,
    four_of_five_beyond_1_sigma,
    individuals_limits,
    moving_ranges,
    two_of_three_beyond_2_sigma,
    western_electric,
    z_scores,
)


def test_limits_are_the_mean_and_the_average_moving_range_over_d2() -> None:
    limits = individuals_limits([1.0, 3.0, 2.0, 6.0])
    assert limits is not None
    assert moving_ranges([1.0, 3.0, 2.0, 6.0]) == [2.0, 1.0, 4.0]
    assert limits.centre == 3.0
    assert limits.sigma == pytest.approx((7.0 / 3) / 1.128)
    assert (limits.lcl, limits.ucl) == pytest.approx((3.0 - 3 * limits.sigma, 3.0 + 3 * limits.sigma))
    assert limits.line(2) == pytest.approx(3.0 + 2 * limits.sigma)
    assert individuals_limits([1.0]) is None and individuals_limits([]) is None


def test_a_trend_inside_the_baseline_does_not_widen_sigma_as_the_standard_deviation_would() -> None:
    ramp = [0.1 * i for i in range(20)]  # a steady drift, no scatter at all
    limits = individuals_limits(ramp)
    assert limits is not None
    assert limits.sigma == pytest.approx(0.1 / D2)
    assert float(np.std(ramp, ddof=1)) > 5 * limits.sigma


def test_z_scores_are_sigmas_from_the_centre_line() -> None:
    assert z_scores([1.0, 4.0, -2.0], Limits(centre=1.0, sigma=0.5)) == [0.0, 6.0, -6.0]


def fired(z: list[float]) -> list[tuple[int, int, int]]:
    """(rule, index, side) of every signal."""
    return [(s.rule, s.index, s.side) for s in western_electric(z)]


def test_rule_1_one_point_beyond_3_sigma_on_either_side() -> None:
    assert fired([0.5, 3.2, -0.5, -3.01, 3.0]) == [(1, 1, 1), (1, 3, -1)]  # 3.0 itself is not beyond
    [s] = beyond_3_sigma([0.0, -3.5])
    assert (s.points, s.name) == ((1,), "1 point beyond 3 sigma")


def test_rule_2_two_of_three_beyond_2_sigma_on_the_same_side() -> None:
    assert fired([2.5, 0.0, 2.1]) == [(2, 2, 1)]
    assert fired([-2.5, -2.1, 0.0]) == [(2, 1, -1)]  # the window's last value completes it: at index 1
    assert [(s.index, s.points) for s in two_of_three_beyond_2_sigma([0.0, 2.5, 2.2])] == [(2, (0, 1, 2))]
    assert fired([2.5, 0.0, 0.0, 2.1]) == []  # two beyond, but not within three
    assert fired([2.5, -2.5, 0.0]) == []  # beyond on opposite sides
    assert fired([2.5, 2.1, 0.0]) == [(2, 1, 1)]  # the third value within does not fire it again


def test_rule_3_four_of_five_beyond_1_sigma_on_the_same_side() -> None:
    assert fired([1.5, 1.2, 0.0, 1.9, 1.1]) == [(3, 4, 1)]
    assert fired([1.5, 1.2, 0.0, 1.9, 0.0]) == []  # three of five
    assert fired([-1.5, -1.2, -1.1, 1.9, -1.1]) == [(3, 4, -1)]
    [s] = four_of_five_beyond_1_sigma([1.5, 1.2, 0.0, 1.9, 1.1])
    assert s.points == (0, 1, 2, 3, 4) and s.name == RULES[3]


def test_rule_4_eight_in_a_row_on_one_side_and_every_one_after() -> None:
    assert fired([0.5] * 7) == []
    assert fired([0.5] * 9) == [(4, 7, 1), (4, 8, 1)]
    assert fired([-0.2] * 4 + [0.0] + [-0.2] * 4) == []  # a value on the centre line breaks the run
    assert [s.points for s in eight_on_one_side([-0.1] * 8)] == [tuple(range(8))]


def test_a_growing_error_fires_the_rules_in_their_order_of_sensitivity() -> None:
    z = [0.4 * i for i in range(1, 12)]  # 0.4, 0.8, ... sigmas: a steady drift
    first = {}
    for s in western_electric(z):
        first.setdefault(s.rule, s.index)
    assert first == {3: 5, 2: 6, 1: 7, 4: 7}


@pytest.mark.statistics
def test_in_control_data_fire_each_rule_at_its_exact_rate() -> None:
    # The chance that a value of standard normal data completes each rule's pattern, on either side.
    p1, p2, p3 = (0.5 * math.erfc(k / math.sqrt(2)) for k in (1.0, 2.0, 3.0))
    exact = {1: 2 * p3,
             2: 2 * p2 * (1 - (1 - p2) ** 2),
             3: 2 * p1 * (4 * p1**3 * (1 - p1) + p1**4),
             4: 2 * 0.5**8}
    z = np.random.default_rng(7).normal(size=200_000).tolist()
    signals = western_electric(z)
    for rule, p in exact.items():
        # 3.5 sd of rule 1's count; rules 3 and 4 fire in clusters (their windows overlap), wider than binomial
        assert sum(s.rule == rule for s in signals) / len(z) == pytest.approx(p, rel=0.15), f"rule {rule}"
