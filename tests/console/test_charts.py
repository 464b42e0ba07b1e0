"""The rig's control charts from index rows and record values made here: runs in order, a baseline that sets the
limits, the rules judging the runs after it, the flags a stable gimbal does not raise and a wearing one does
long before its rotations fail their check; and from a small results store, through the record's own checks."""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from linecal.console.chart_store import ControlCache
from linecal.console.charts import rig_values, station_charts, station_runs
from linecal.console.config import ControlCharts, load_console
from linecal.console.rig_checks import RIG_CHECK_KEYS
from services.results.store import IndexRow, ResultStore
from shared.errors import ConfigError
from shared.records import LimitCheck, SensorCalibration, Verdict
from tests.services.results.units import store_request

T0 = datetime(2025, 3, 1, 6, 0, tzinfo=UTC)
#: The simulated rig's run-to-run scatter of each check (a run's mean over its two units), from the demo line.
SCATTER = {"gyro.rotation_angle_x": 0.012, "gyro.rotation_angle_y": 0.015, "gyro.rotation_angle_z": 0.009,
           "unit.pose_angle_rms": 0.003, "unit.still_gyro_sd": 0.0015, "unit.verify_gravity_angle": 0.011,
           "unit.verify_rotation_angle": 0.09}
LEVEL = {"gyro.rotation_angle_x": -0.07, "gyro.rotation_angle_y": 0.23, "gyro.rotation_angle_z": -0.07,
         "unit.pose_angle_rms": 0.134, "unit.still_gyro_sd": 0.123, "unit.verify_gravity_angle": 0.108,
         "unit.verify_rotation_angle": 0.18}
#: The product's limit of the rotation checks (sim-imu.toml's rotation_angle_max_error_deg, before its margin).
ROTATION_LIMIT_DEG = 1.0


def line(stations: dict[str, float], runs: int, seed: int, slots: int = 2
         ) -> tuple[list[IndexRow], dict[str, dict[str, float]]]:
    """Index rows and record values of ``runs`` runs on each station (its servo wear in deg more turned per run
    on the roll axis: the x and z rotations), one run every 4 minutes."""
    rng = np.random.default_rng(seed)
    rows: list[IndexRow] = []
    values: dict[str, dict[str, float]] = {}
    for sid, wear_deg in stations.items():
        for run in range(runs):
            ended = T0 + timedelta(minutes=4 * run)
            noise = {k: rng.normal(scale=sd) for k, sd in SCATTER.items()}
            for slot in range(slots):
                path = f"SN-{sid}-{run}-{slot}/{sid}-run-{run}"
                rows.append(IndexRow(f"SN-{sid}-{run}-{slot}", f"{sid}-run-{run}", sid, "l", "PASS",
                                     ended.isoformat(), path))
                values[path] = {k: LEVEL[k] + noise[k] for k in SCATTER}
                for k in ("gyro.rotation_angle_x", "gyro.rotation_angle_z"):
                    values[path][k] += wear_deg * run
    return rows, values


def charts_of(rows: list[IndexRow], values: dict[str, dict[str, float]], cfg: ControlCharts
              ) -> dict[str, dict[str, Any]]:
    return {sid: station_charts(sid, runs, values, cfg) for sid, runs in station_runs(rows).items()}


def test_runs_are_the_stations_batches_in_order_of_their_last_unit() -> None:
    rows = [IndexRow("A", "r2", "g1", "l", "PASS", "2025-03-01T08:00:00+00:00", "A/r2"),
            IndexRow("B", "r1", "g1", "l", "FAIL", "2025-03-01T09:00:00+01:00", "B/r1"),  # 08:00 UTC: first by id
            IndexRow("C", "r1", "g1", "l", "PASS", "2025-03-01T07:00:00", "C/r1"),
            IndexRow("D", "r9", "g2", "l", "PASS", "2025-03-01T06:00:00+00:00", "D/r9")]
    runs = station_runs(rows)
    assert [(r.run_id, [x.unit_serial for x in r.rows]) for r in runs["g1"]] == [("r1", ["B", "C"]), ("r2", ["A"])]
    assert [r.run_id for r in runs["g2"]] == ["r9"]
    later = station_runs(rows, {"g1": datetime(2025, 3, 1, 8, 0)})  # serviced: r1 (08:00) starts the chart again
    assert [r.run_id for r in later["g1"]] == ["r1", "r2"] and [r.run_id for r in later["g2"]] == ["r9"]
    assert station_runs(rows, {"g1": datetime(2025, 3, 1, 8, 1, tzinfo=UTC)}).get("g1") is None


def test_until_the_baseline_is_on_file_a_chart_has_its_values_and_no_limits() -> None:
    rows, values = line({"g1": 0.0}, runs=5, seed=1)
    chart = charts_of(rows, values, ControlCharts(baseline_runs=8))["g1"]["charts"][0]
    assert chart["check"] == "gyro.rotation_angle_x" and chart["centre"] is None and chart["signals"] == []
    assert chart["note"] == "baseline: 5 of its 8 runs on file; no limits yet"
    assert [p["units"] for p in chart["points"]] == [2] * 5 and all(p["baseline"] for p in chart["points"])


def test_the_baseline_sets_the_limits_and_only_the_runs_after_it_are_judged() -> None:
    rows, values = line({"g1": 0.0}, runs=12, seed=2)
    values["SN-g1-11-0/g1-run-11"]["gyro.rotation_angle_x"] += 1.0  # one unit of the last run sees a jump
    cfg = ControlCharts(baseline_runs=8)
    chart = charts_of(rows, values, cfg)["g1"]["charts"][0]
    base = [p["value"] for p in chart["points"][:8]]
    assert chart["centre"] == pytest.approx(np.mean(base))
    assert chart["sigma"] == pytest.approx(np.mean(np.abs(np.diff(base))) / 1.128)
    assert chart["ucl"] == pytest.approx(chart["centre"] + 3 * chart["sigma"])
    last = chart["points"][-1]
    assert last["value"] == pytest.approx(
        np.mean([values[f"SN-g1-11-{s}/g1-run-11"]["gyro.rotation_angle_x"] for s in (0, 1)]))
    assert 1 in last["rules"] and chart["signals"][-1] == {
        "rule": 1, "name": "1 point beyond 3 sigma", "run": 11, "run_id": "g1-run-11", "value": last["value"],
        "side": "above", "recent": True}
    [flag] = charts_of(rows, values, cfg)["g1"]["flags"]
    assert flag["check"] == "gyro.rotation_angle_x" and flag["rule"] == 1
    assert flag["text"] == ("rotation angle error, x (turned minus commanded): Western Electric rule 1 (1 point "
                            "beyond 3 sigma), above the centre line, at run g1-run-11")


def test_a_stable_gimbal_is_not_flagged_and_the_same_gimbal_wearing_is_flagged_before_its_rotations_fail() -> None:
    cfg = ControlCharts()  # the shipped settings: a baseline of 50 runs
    stable_rows, stable = line({"g1": 0.0}, runs=60, seed=3)
    worn_rows, worn = line({"g1": 0.01}, runs=60, seed=3)  # the same noise; 0.01 deg more per run, from the start
    assert charts_of(stable_rows, stable, cfg)["g1"]["flags"] == []
    first = None
    for runs in range(cfg.baseline_runs, 61):
        keep = {f"g1-run-{i}" for i in range(runs)}
        got = charts_of([r for r in worn_rows if r.run_id in keep], worn, cfg)["g1"]
        if got["flags"]:
            first = runs
            break
    assert first == cfg.baseline_runs + 1  # the first run judged after the baseline's 50 is flagged
    flagged = {f["check"] for f in got["flags"]}
    assert flagged <= {"gyro.rotation_angle_x", "gyro.rotation_angle_z"} and flagged
    worst = max(abs(v[k]) for v in worn.values() for k in flagged)
    assert worst < ROTATION_LIMIT_DEG * 0.6  # even at the 60th run, well inside the check's limit: no unit failed


def test_every_chart_is_judged_but_only_the_flag_checks_and_rules_flag_the_station() -> None:
    rows, values = line({"g1": 0.0}, runs=10, seed=4)
    for slot in (0, 1):
        values[f"SN-g1-9-{slot}/g1-run-9"]["unit.still_gyro_sd"] += 1.0  # noisy: not one of the flag checks
    charts = charts_of(rows, values, ControlCharts(baseline_runs=8))["g1"]
    noise = next(c for c in charts["charts"] if c["check"] == "unit.still_gyro_sd")
    assert [s["rule"] for s in noise["signals"]] == [1] and charts["flags"] == []
    flagged = charts_of(rows, values, ControlCharts(baseline_runs=8, flag_checks=["unit.still_gyro_sd"]))["g1"]
    assert [f["check"] for f in flagged["flags"]] == ["unit.still_gyro_sd"]
    assert charts_of(rows, values, ControlCharts(baseline_runs=8, flag_checks=["unit.still_gyro_sd"],
                                                 flag_rules=[2, 3, 4]))["g1"]["flags"] == []


def test_a_signal_flags_the_station_only_while_it_is_among_its_recent_runs() -> None:
    rows, values = line({"g1": 0.0}, runs=12, seed=5)
    for slot in (0, 1):
        values[f"SN-g1-9-{slot}/g1-run-9"]["gyro.rotation_angle_y"] += 1.0  # run 10 of 12
    assert charts_of(rows, values, ControlCharts(baseline_runs=8))["g1"]["flags"] == []  # two runs ago
    [flag] = charts_of(rows, values, ControlCharts(baseline_runs=8, recent_runs=3))["g1"]["flags"]
    assert (flag["check"], flag["run_id"]) == ("gyro.rotation_angle_y", "g1-run-9")


def test_a_chart_shows_its_baseline_and_its_latest_runs() -> None:
    rows, values = line({"g1": 0.0}, runs=40, seed=6, slots=1)
    chart = charts_of(rows, values, ControlCharts(baseline_runs=10, history_runs=8))["g1"]["charts"][0]
    assert [p["run"] for p in chart["points"]] == [*range(10), *range(32, 40)]


@pytest.mark.statistics
def test_stable_gimbals_are_rarely_flagged_and_wearing_ones_always() -> None:
    cfg = ControlCharts()
    stable = worn = 0
    for seed in range(200):
        rows, values = line({"ok": 0.0, "worn": 0.01}, runs=60, seed=100 + seed, slots=1)
        got = charts_of(rows, values, cfg)
        stable += bool(got["ok"]["flags"])
        worn += bool(got["worn"]["flags"])
    # four flag charts under four rules, limits from 50 runs: a stable gimbal is flagged at about 9 % of its runs
    # (600 of them measured: docs/control-charts.md); 0.1 deg of wear in 10 runs always
    assert stable < 0.15 * 200
    assert worn == 200


def _record(serial: str, run_id: str, station: str, ended: str, rotation_x_deg: float | None) -> Any:
    req = store_request(serial, run_id)
    gyro = req.record.gyro
    assert isinstance(gyro, SensorCalibration)
    gyro_checks = [LimitCheck(name="gain_x", value=0.015, passed=True),
                   LimitCheck(name="rotation_angle_x", value=rotation_x_deg, passed=rotation_x_deg is not None)]
    return req.record.model_copy(update={
        "station": station, "ended_at": ended, "verdict": Verdict.PASS,
        "checks": [LimitCheck(name="pose_angle_rms", value=0.13, high=1.5, passed=True, unit="deg"),
                   LimitCheck(name="segment_time", value=0.01, passed=True),
                   LimitCheck(name="still_gyro_sd", value=None, passed=None, detail="not done")],
        "gyro": gyro.model_copy(update={"checks": gyro_checks})})


def test_a_records_rig_values_are_its_charted_checks_that_were_measured() -> None:
    got = rig_values(_record("SN-1", "r1", "g1", "2025-03-01T08:00:00+00:00", -0.07))
    assert got == {"unit.pose_angle_rms": 0.13, "gyro.rotation_angle_x": -0.07}
    assert set(got) <= set(RIG_CHECK_KEYS)
    assert rig_values(_record("SN-1", "r1", "g1", "2025-03-01T08:00:00+00:00", None)) == {"unit.pose_angle_rms": 0.13}


def test_the_charts_of_a_results_store_read_each_record_once_and_a_station_again_when_it_files(
        tmp_path: Path) -> None:
    store = ResultStore(tmp_path / "results")
    for i in range(4):
        store.store(_record(f"SN-{i}", f"g1-run-{i}", "g1", f"2025-03-01T08:0{i}:00+00:00", -0.07 + 0.001 * i), {})
    store.store(_record("SN-9", "g2-run-1", "g2", "2025-03-01T09:00:00+00:00", 0.2), {})
    cache = ControlCache(ControlCharts(baseline_runs=3))
    g1, g2 = cache.stations(store.out, store.list())
    assert (g1["station"], g1["runs"], g2["station"], g2["runs"]) == ("g1", 4, "g2", 1)
    rotation = next(c for c in g1["charts"] if c["check"] == "gyro.rotation_angle_x")
    assert [p["value"] for p in rotation["points"]] == pytest.approx([-0.07, -0.069, -0.068, -0.067])
    assert rotation["centre"] == pytest.approx(-0.069)
    (store.out / "SN-0" / "g1-run-0" / "calibration.json").unlink()  # read already: the cache has it
    store.store(_record("SN-8", "g2-run-2", "g2", "2025-03-01T09:10:00+00:00", 0.3), {})
    g1_again, g2_again = cache.stations(store.out, store.list())
    assert g1_again is g1 and g2_again["runs"] == 2  # g1's rows did not change: not made again
    (store.out / "SN-8" / "g2-run-2" / "calibration.json").write_text("{}")  # a fresh cache cannot read it
    [fresh] = [s for s in ControlCache(ControlCharts()).stations(store.out, store.list()) if s["station"] == "g2"]
    rotation = next(c for c in fresh["charts"] if c["check"] == "gyro.rotation_angle_x")
    assert [p["run_id"] for p in rotation["points"]] == ["g2-run-1"]  # the unreadable record is left out
    assert ControlCache(ControlCharts(baseline_from={"g1": datetime(2026, 1, 1)})).stations(
        store.out, [r for r in store.list() if r.station == "g1"]) == []  # nothing since its service
    store.close()

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_the_control_settings_of_a_console_file(tmp_path: Path) -> None:
    assert load_console(DEPLOY / "console.toml").control == ControlCharts()  # the shipped file says the defaults
    path = tmp_path / "console.toml"
    base = 'line = "l"\nresults_dir = "results"\n[control]\n'
    path.write_text(base + 'baseline_runs = 30\nflag_rules = [1, 2]\n[control.baseline_from]\ngimbal-03 = '
                    '2025-06-02T14:00:00Z\n')
    cfg = load_console(path).control
    assert (cfg.baseline_runs, cfg.flag_rules) == (30, [1, 2])
    assert cfg.baseline_from == {"gimbal-03": datetime(2025, 6, 2, 14, 0, tzinfo=UTC)}
    for bad, words in (('flag_checks = ["unit.gain_x"]', "flag_checks names unit.gain_x"),
                       ("flag_rules = [5]", "flag_rules"), ("baseline_runs = 1", "baseline_runs"),
                       ('baseline_from = { "a/b" = 2025-06-02T14:00:00Z }', "station id 'a/b'")):
        path.write_text(base + bad + "\n")
        with pytest.raises(ConfigError, match=re.escape(words)):
            load_console(path)
