"""The honesty suite's sample, drawn once per test session: the demo's 16 units and more seeds (320 units), 16
independent units of an imperfect rig and the demo's 16 on the designed routine (``deploy/routine-30s.toml``),
each block its own in-process line (``world.py``).

``pytest --honesty-dir DIR`` keeps the blocks in ``DIR`` and reuses those already there (made for the same
block): quicker when only the tests change, stale once the fits do; without it they live in pytest's
temporary directory and are drawn afresh. The table of the last session is kept in pytest's cache
(``python -m tests.honesty.table --last``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.honesty.metrics import report
from tests.honesty.world import DEMO, DESIGNED, RIG, SAMPLE, UnitSample, collect

#: Where the last session's table is kept in pytest's cache.
CACHE_KEY = "linecal/honesty/table"


@dataclass(frozen=True, repr=False)
class World:
    #: The 320 units the per-class criteria are judged on (the demo's 16 among them).
    sample: list[UnitSample]
    #: The demo's 8 gimbals x 2 units (seed 1).
    demo: list[UnitSample]
    #: Independent units of the rig whose rotations miss 180 deg by 0.3 deg.
    rig: list[UnitSample]
    #: The demo's 8 gimbals x 2 units on the designed routine.
    designed: list[UnitSample]
    wall_s: float
    table: str

    def __repr__(self) -> str:  # what a failing test's traceback shows of its fixture: the table says the rest
        return f"World({len(self.sample)} units, {len(self.rig)} of the rig, drawn in {self.wall_s:.0f} s)"


@pytest.fixture(scope="session")
def world(tmp_path_factory: pytest.TempPathFactory, pytestconfig: pytest.Config) -> World:
    keep = pytestconfig.getoption("honesty_dir")
    root = Path(keep) if keep else tmp_path_factory.mktemp("honesty")
    root.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    units = collect((*SAMPLE, RIG, DESIGNED), root, reuse=bool(keep))
    wall = time.monotonic() - start
    sample = [u for u in units if u.block in {b.name for b in SAMPLE}]
    demo = [u for u in units if u.block == DEMO.name]
    designed = [u for u in units if u.block == DESIGNED.name]
    table = report(sample, demo, designed) + f"\n\nthe harness drew {len(units)} units in {wall:.0f} s"
    pytestconfig.cache.set(CACHE_KEY, table)
    return World(sample, demo, [u for u in units if u.block == RIG.name], designed, wall, table)
