"""``linecal routine check`` predicts the budget the records then state: within 15 % per parameter class.

The prediction runs the real fitters on the ideal datasets a nominal unit would record on the routine
(``services/calibration/ideal.py``); the records are the demo's units, drawn through the real line. Each
class is compared by the median over the units of its stated ``u`` (the units' gains and biases differ
from nominal by a few per cent, so single units scatter around the prediction).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from linecal.routine_check import routine_prediction
from services.calibration.design import Nominal
from shared.product import Product, load_product
from stations.config import load_station
from stations.routine import default_routine
from stations.sim.truth import UnitSpread
from tests.honesty.conftest import World
from tests.honesty.world import UnitSample

pytestmark = pytest.mark.honesty

ROOT = Path(__file__).resolve().parents[2]
WITHIN = 0.15


def stated_median(units: Sequence[UnitSample], sensor: str, part: str) -> np.ndarray:
    """Per axis, the median over ``units`` of the stated u (gains relative to themselves)."""
    rows = []
    for u in units:
        cal = getattr(u.record, sensor)
        q = cal.quality
        if part == "gain":
            gain = np.abs(np.asarray(cal.gain_diagonal(), dtype=float))
            rows.append(np.asarray(cal.gain_std_diagonal(), dtype=float) / gain)
        else:
            rows.append(np.asarray(q.bias_std, dtype=float))
    return np.asarray(np.median(np.array(rows), axis=0), dtype=float)


def nominal_unit(product: Product) -> Nominal:
    """A nominal unit of the product with the simulated units' typical offsets (one sd on every axis): a
    magnetometer's hard iron of half the field tilts eq. 6's geometry and raises its bias's u by ~15 %."""
    spread = UnitSpread()
    return replace(Nominal.from_limits(product.limits()), accel_bias=(spread.accel_bias_sd_mps2,) * 3,
                   mag_bias=(spread.mag_bias_sd,) * 3)


@pytest.mark.parametrize(("sensor", "part"), [(s, p) for s in ("accel", "mag", "gyro") for p in ("gain", "bias")])
def test_routine_check_predicts_the_records_budget(world: World, sensor: str, part: str) -> None:
    station = load_station(ROOT / "deploy" / "station-sim.toml")
    product = load_product(ROOT / "shared" / "products" / "sim-imu.toml")
    report = routine_prediction(default_routine(), station.gimbal, station.noise, None, product, 2,
                                nominal=nominal_unit(product))
    predicted = np.asarray(report["predicted_u"][sensor]["gain_rel" if part == "gain" else "bias"], dtype=float)
    stated = stated_median(world.demo, sensor, part)
    ratio = stated / predicted
    assert np.all(np.abs(ratio - 1) <= WITHIN), (
        f"{sensor} {part}: records' median u / predicted u = {ratio.round(3).tolist()} (stated {stated.tolist()}, "
        f"predicted {predicted.tolist()})")
