"""The routine ``linecal routine design`` made (``deploy/routine-30s.toml``) on the demo's 8 gimbals x 2 units,
drawn through the real line against the simulator's truth: every unit PASS, each run within 32 s on its station's
clock, every gain within 0.5 % of the truth, each sensor's errors within its stated uncertainty, the gyro's gains
within 3e-4 rms; and ``linecal routine check`` predicts the records' budget."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from linecal.routine_check import routine_prediction, servo_timing
from services.calibration.design import Nominal
from shared.product import load_product
from stations.config import load_station
from stations.routine import load_routine
from tests.honesty.conftest import World
from tests.honesty.metrics import designed_failures
from tests.honesty.test_prediction import WITHIN, stated_median
from tests.honesty.world import DESIGNED

pytestmark = pytest.mark.honesty

ROOT = Path(__file__).resolve().parents[2]


def test_the_designed_routine_passes_every_unit_within_its_cycle_and_its_uncertainty(world: World) -> None:
    assert len(world.designed) == 16
    assert {u.record.routine_name for u in world.designed} == {"line-30s"}
    failures = designed_failures(world.designed)
    assert not failures, "\n".join(failures) + "\n\n" + world.table


def test_the_runs_take_what_routine_check_predicts(world: World) -> None:
    station = load_station(ROOT / "deploy" / "station-sim.toml")
    assert DESIGNED.routine is not None
    routine = load_routine(ROOT / DESIGNED.routine)
    doc = routine_prediction(routine, station.gimbal, station.noise, None, None, 2, servo_timing(station))
    runs = [u.record.cycle_s for u in world.designed]
    # on the virtual clock: the same however busy the machine; settle detection ends a window early or late
    assert all(r is not None and abs(r - doc["cycle_s"]) <= 0.5 for r in runs), (runs, doc["cycle_s"])


@pytest.fixture(scope="module")
def predicted(world: World) -> list[dict[str, Any]]:
    """What ``routine check`` predicts for each designed unit at its own true gains and biases: on this routine's
    16 poses a hard iron of a third of the field moves the magnetometer bias's u by +-20 % with its signs, which
    one nominal unit for all cannot stand for."""
    station = load_station(ROOT / "deploy" / "station-sim.toml")
    product = load_product(ROOT / "shared" / "products" / "sim-imu.toml")
    assert DESIGNED.routine is not None
    routine = load_routine(ROOT / DESIGNED.routine)
    out = []
    for u in world.designed:
        t = u.truth
        nominal = Nominal(accel=tuple(np.diag(t.accel.K)), mag=tuple(np.diag(t.mag.K)), gyro=tuple(np.diag(t.gyro.K)),
                          accel_bias=tuple(t.accel.b), mag_bias=tuple(t.mag.b))  # type: ignore[arg-type]
        out.append(routine_prediction(routine, station.gimbal, station.noise, None, product, 2, servo_timing(station),
                                      nominal=nominal)["predicted_u"])
    return out


@pytest.mark.parametrize(("sensor", "part"), [(s, p) for s in ("accel", "mag", "gyro") for p in ("gain", "bias")])
def test_routine_check_predicts_the_designed_routines_budget(world: World, predicted: list[dict[str, Any]],
                                                            sensor: str, part: str) -> None:
    """The records' median u within 15 % of the median of what the prediction gives each unit."""
    each = np.array([p[sensor]["gain_rel" if part == "gain" else "bias"] for p in predicted], dtype=float)
    ratio = stated_median(world.designed, sensor, part) / np.median(each, axis=0)
    assert np.all(np.abs(ratio - 1) <= WITHIN), f"{sensor} {part}: records' median u / predicted u = {ratio.round(3)}"
