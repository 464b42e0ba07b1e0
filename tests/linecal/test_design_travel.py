"""A designed routine's travel: its move times are what ``plan_routine`` charges, a pose's cheapest insertion is
the best of putting it anywhere, and the route's local search keeps every node and never lengthens the route."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from linecal.design_model import DesignInputs, DesignOptions
from linecal.design_travel import Node, Spin, Still, Timing, improve_route
from linecal.routine_check import servo_timing
from linecal.routine_design import Designer
from shared.product import load_product
from stations.config import load_station
from stations.routine import plan_routine

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def designer() -> Designer:
    cfg = load_station(ROOT / "deploy" / "station-sim.toml")
    product = load_product(ROOT / "shared" / "products" / "sim-imu.toml")
    return Designer(DesignInputs(cfg.gimbal, cfg.noise, cfg.site, product, 2, servo_timing(cfg)),
                    DesignOptions(grid_deg=45.0))


def _nodes(d: Designer) -> list[Node]:
    spins = d.spins()
    at = d.travel.index
    return [Still(at[(0.0, 0.0, 45.0)]), spins["x"][0], Still(at[(90.0, 45.0, 0.0)]), spins["z"][3],
            Still(at[(0.0, -45.0, -45.0)]), Still(at[(180.0, 90.0, 45.0)]), spins["y"][1]]


def test_the_routes_time_is_what_plan_routine_charges_for_its_routine(designer: Designer) -> None:
    nodes = _nodes(designer)
    t = Timing(0.4, (("x", 0.6), ("z", 1.1), ("y", 0.3)))
    routine = designer.routine(nodes, t)
    assert designer.seconds(nodes, t) == pytest.approx(plan_routine(routine, designer.inputs.gimbal,
                                                                    designer.inputs.servos).cycle_s, rel=1e-12)


def test_the_cheapest_insertion_is_the_best_of_every_place(designer: Designer) -> None:
    nodes = _nodes(designer)
    candidates = np.arange(0, len(designer.travel.poses), 7)
    added, where = designer.travel.insertion_s(nodes, candidates)
    base = designer.travel.moves_s(nodes)
    for c, a, w in zip(candidates, added, where, strict=True):
        each = [designer.travel.moves_s([*nodes[:k], Still(int(c)), *nodes[k:]]) - base for k in range(len(nodes) + 1)]
        assert a == pytest.approx(min(each), abs=1e-9) and each[w] == pytest.approx(min(each), abs=1e-9)


def test_local_search_keeps_every_node_and_shortens_a_bad_order(designer: Designer) -> None:
    nodes = _nodes(designer)
    bad = [nodes[i] for i in (5, 0, 3, 4, 1, 6, 2)]
    better = improve_route(designer.travel, bad)
    key = [n.pose if isinstance(n, Still) else tuple(sorted((n.start, n.end))) for n in better]
    assert sorted(key, key=str) == sorted((n.pose if isinstance(n, Still) else tuple(sorted((n.start, n.end)))
                                           for n in bad), key=str)
    assert designer.travel.moves_s(better) < designer.travel.moves_s(bad)
    assert improve_route(designer.travel, better) == better  # a local optimum stays put
    spins = [n for n in better if isinstance(n, Spin)]
    assert {s.axis for s in spins} == {"x", "y", "z"}
