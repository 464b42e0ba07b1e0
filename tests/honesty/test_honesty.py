"""Honest records, judged against the simulator's truth on units drawn through the real line.

Every record states its parameters' combined standard uncertainty ``u``; over many units about 95 % of
the errors must lie within ``2u`` and ``error / u`` must spread as a standard normal does. A ``u`` too
small (an error source left out) or too large (one counted twice) fails, and so does a model that
leaves a true term out (the worst-direction vector error). Failures print the whole table."""

from __future__ import annotations

import pytest

from tests.honesty.conftest import World
from tests.honesty.metrics import (
    VECTOR_P95_MAX,
    all_stats,
    class_names,
    demo_shaped_blocks,
    demo_shaped_table,
    gyro_demo_failures,
    gyro_demo_rows,
    vector_stats,
)

pytestmark = pytest.mark.honesty


def test_the_sample_is_the_demo_and_more_seeds(world: World) -> None:
    assert len(world.sample) >= 320
    assert len(world.demo) == 16
    assert len({(u.block, u.serial) for u in world.sample}) == len(world.sample)
    assert all(len(u.still_windows) == 6 for u in world.sample), "every unit has its rotations' six still windows"


def test_gyro_gain_on_the_demos_16_units_rms_and_spread(world: World) -> None:
    """The demo's 8 gimbals x 2: gyro gain error rms <= 3e-4 on every axis, sd(error/u) <= 1.5."""
    failures = [f for f in gyro_demo_failures(gyro_demo_rows(world.demo)) if "within 2u" not in f]
    assert not failures, "\n".join(failures) + "\n\n" + world.table


@pytest.mark.xfail(strict=True, reason="seed 1's 16 units give 43 of 48 gyro gains within 2u (89.6 %), one short of "
                   "90 %: a draw an honest u gives 6.6 % of blocks of 48 gains. Their errors are the noise's (drawn "
                   "again with every white noise at a tenth, each error is a tenth, the rest under 0.16 of u), and "
                   "over 20 more blocks of the demo's shape (seeds 10-29, 960 gains) sd(error/u) is 0.99 +- 0.02, "
                   "95.2 % within 2u, 2 of the 20 blocks under 90 % (test_the_demos_criterion_holds_as_often_"
                   "as_an_honest_u_holds_it)")
def test_gyro_gain_on_the_demos_16_units_within_2u(world: World) -> None:
    """The demo's 8 gimbals x 2: >= 90 % of the gyro gains within 2u."""
    failures = [f for f in gyro_demo_failures(gyro_demo_rows(world.demo)) if "within 2u" in f]
    assert not failures, "\n".join(failures) + "\n\n" + world.table


def test_the_demos_criterion_holds_as_often_as_an_honest_u_holds_it(world: World) -> None:
    """Over every block of the demo's shape (the demo and ten more seeds), the blocks with >= 90 % of their
    48 gyro gains within 2u: at least as many as an honest u gives but 1 % of the time (a u a quarter too
    small meets it in under 40 % of blocks)."""
    blocks = demo_shaped_blocks(world.sample)
    assert len(blocks.rows) >= 11, blocks.rows
    assert blocks.met >= blocks.least, demo_shaped_table(blocks) + "\n\n" + world.table


@pytest.mark.parametrize("sensor", ["accel", "mag", "gyro"])
def test_every_parameter_class_states_an_honest_u(world: World, sensor: str) -> None:
    """Over the 320 units: per class within 2u in [0.93, 0.99] and sd(error/u) in [0.8, 1.25]."""
    found = all_stats(world.sample)
    mine = {name: found[name] for name in class_names(sensor) if name in found}
    failures = [f"{name}: {'; '.join(f)}" for name, row in mine.items() if (f := row.failures())]
    assert not failures, "\n".join(failures) + "\n\n" + world.table


@pytest.mark.parametrize("sensor", ["accel", "mag"])
def test_worst_direction_vector_error(world: World, sensor: str) -> None:
    """The 95th percentile over units of the worst-direction calibrated vector error: <= 6e-4 (accel),
    <= 8e-4 (mag) of the field."""
    v = vector_stats(world.sample, sensor)
    assert v.p95 <= VECTOR_P95_MAX[sensor], (f"{sensor}: p95 {v.p95:.3g} > {VECTOR_P95_MAX[sensor]:g} "
                                             f"({v.p95 / VECTOR_P95_MAX[sensor]:.1f}x)\n\n{world.table}")
