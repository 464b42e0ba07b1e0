"""The criteria tell an honest record from a dishonest one: the same records stating less than their ``u``
(halved, or without the biggest term of their uncertainty budget) must fail. A mutant of a record that
fails already proves nothing, so each test first wants the records themselves to pass."""

from __future__ import annotations

import pytest

from tests.honesty.conftest import World
from tests.honesty.metrics import (
    SENSORS,
    NoBudgetError,
    all_stats,
    biggest_term,
    class_names,
    class_table,
    halved,
    without_term,
)

pytestmark = pytest.mark.honesty

CLASSES = [name for sensor in SENSORS for name in class_names(sensor)]


def _records_pass(world: World, names: list[str]) -> None:
    base = all_stats(world.sample)
    failing = {n: base[n].failures() for n in names if n in base and base[n].failures()}
    assert not failing, ("the records fail the criteria themselves, so no mutant of them can be told apart: "
                         + "; ".join(f"{n}: {', '.join(f)}" for n, f in failing.items()) + "\n\n" + world.table)


def test_halved_u_fails_every_class(world: World) -> None:
    present = list(all_stats(world.sample))
    _records_pass(world, present)
    mutant = all_stats(world.sample, halved)
    passing = [n for n, row in mutant.items() if not row.failures()]
    assert not passing, (f"with every u halved these classes still pass: {', '.join(passing)}\n\n"
                         + class_table(mutant.values()))


@pytest.mark.parametrize("class_name", CLASSES)
def test_dropping_the_biggest_budget_term_fails_its_class(world: World, class_name: str) -> None:
    base = all_stats(world.sample)
    if class_name not in base:
        pytest.skip(f"no record fits {class_name}: its sensor's model is diagonal")
    try:
        term = biggest_term(world.sample, class_name)
    except NoBudgetError as exc:
        pytest.fail(f"{class_name}: {exc}; the mutant test needs the record's budget terms by name\n\n{world.table}")
    _records_pass(world, [class_name])
    mutant = all_stats(world.sample, without_term(term))
    row = mutant[class_name]
    assert row.failures(), (f"{class_name}: without its biggest budget term {term!r} the class still passes "
                            f"(within 2u {row.within_2u:.3f}, sd(error/u) {row.sd_z:.3g})\n\n"
                            + class_table(mutant.values()))
