"""``linecal demo``: faults injected by name, the verdict on what the line caught, the simulator's truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from linecal.demo_cli import FAULTS, affected_units, judge
from shared.records import SensorCalibration, load_record
from stations.sim.faults import FAULT_NAMES

#: `linecal demo` runs the in-process line: router, solver, results and stations on the bus.
pytestmark = pytest.mark.bus


def test_the_demo_offers_every_fault_of_the_simulator() -> None:
    assert FAULTS == FAULT_NAMES


def test_affected_units_are_one_slot_or_the_whole_gimbal() -> None:
    assert affected_units(None, "g1", 2) == set()
    assert affected_units("rate-error", "g1", 2) == {("g1", 0)}
    assert affected_units("mounted-rotated", "g1", 2) == {("g1", 0)}
    assert affected_units("cal-write-corrupt", "g1", 2) == {("g1", 0)}
    for gimbal_fault in ("servo-short", "moved-pose", "lag"):
        assert affected_units(gimbal_fault, "g1", 2) == {("g1", 0), ("g1", 1)}


def test_judge_wants_exactly_the_affected_units_to_fail() -> None:
    all_pass = {("g1", 0): True, ("g1", 1): True, ("g2", 0): True}
    assert judge(all_pass, set(), None) == (True, "all units PASS")
    ok, msg = judge({**all_pass, ("g2", 0): False}, set(), None)
    assert not ok and "g2 slot 0" in msg
    caught = {**all_pass, ("g1", 0): False}
    ok, msg = judge(caught, {("g1", 0)}, "rate-error")
    assert ok and "exactly the affected unit(s) (g1 slot 0)" in msg
    ok, msg = judge(all_pass, {("g1", 0)}, "rate-error")
    assert not ok and "not caught: g1 slot 0 passed" in msg
    ok, msg = judge({**caught, ("g2", 0): False}, {("g1", 0)}, "rate-error")
    assert not ok and "unaffected unit(s) failed: g2 slot 0" in msg


def test_demo_with_a_moved_pose_fails_exactly_that_gimbal_and_writes_the_truth(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    code = main(["demo", "--stations", "2", "--slots", "1", "--fault", "moved-pose", "--no-plots",
                 "--time-scale", "1000", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "run failed: the station aborted the run: static pose 28 of 45" in text
    assert "fault moved-pose: exactly the affected unit(s) (gimbal-01 slot 0) did not pass" in text
    truth = json.loads((out / "sim-truth.json").read_text())
    assert sorted(truth) == ["SIM-gimbal-01-000-0", "SIM-gimbal-02-000-0"]
    for unit in truth.values():
        assert set(unit) == {"accel", "gyro", "mag"}
        assert all(np.shape(unit[k]["gain"]) == (3, 3) and np.shape(unit[k]["bias"]) == (3,) for k in unit)
    records = [load_record(p.read_text()) for p in out.glob("*/*/calibration.json")]
    assert [r.unit_serial for r in records] == ["SIM-gimbal-02-000-0"]  # nothing for the aborted run
    for kind in ("accel", "mag", "gyro"):  # the record agrees with the truth file, same terms
        cal = getattr(records[0], kind)
        assert isinstance(cal, SensorCalibration)
        true = np.array(truth["SIM-gimbal-02-000-0"][kind]["gain"])
        np.testing.assert_allclose(np.array(cal.gain_diagonal(), dtype=float), np.diag(true), rtol=5e-3)
        if kind != "gyro":
            np.testing.assert_allclose(np.array(cal.bias, dtype=float), truth["SIM-gimbal-02-000-0"][kind]["bias"],
                                       atol=0.05)


@pytest.mark.parametrize(("fault", "check"), [
    ("servo-short", "gyro.rotation_angle_"),  # the rotations stopped 30 deg short: the rig's check fails them
    ("rate-error", "unit.sample_period"),     # the IMU runs 2 % fast
    ("mounted-rotated", "unit.pose_angle_max"),  # seated 90 deg off: its gyro axes are not the ones turned
    ("lag", "unit.segment_time"),             # the agent stalled mid-rotation
    ("cal-write-corrupt", "unit.verify_accel_magnitude"),  # its register stores one gain 1.41x: the fit is good
])
def test_each_fault_fails_only_its_units_naming_the_check(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          fault: str, check: str) -> None:
    out = tmp_path / "out"
    code = main(["demo", "--stations", "2", "--slots", "2", "--fault", fault, "--no-plots", "--time-scale", "1000",
                 "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    affected = {f"SIM-gimbal-01-000-{slot}" for _, slot in affected_units(fault, "gimbal-01", 2)}
    records = {r.unit_serial: r for r in (load_record(p.read_text()) for p in out.glob("*/*/calibration.json"))}
    assert len(records) == 4
    for serial, rec in records.items():
        if serial in affected:
            assert rec.verdict.value in ("FAIL", "ERROR"), serial
            assert any(name.startswith(check) for name in rec.failed_checks()), (serial, rec.failed_checks())
        else:
            assert rec.verdict.value == "PASS", (serial, rec.failed_checks())


def test_demo_refuses_a_routine_file_it_cannot_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "r.toml"
    bad.write_text('name = "x"\n[[steps]]\nkind = "poses"\nposes_deg = [[0, 0]]\n')
    assert main(["demo", "--routine", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "pose 0 is [0.0, 0.0]" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_demo_runs_the_designed_routine_within_its_cycle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``linecal demo --routine deploy/routine-30s.toml``: every unit PASS, each run 30 s or less on its station's
    virtual clock (the wait for the fit, in real time, is not on that clock: the demo prints it beside)."""
    out = tmp_path / "out"
    routine = Path(__file__).resolve().parents[2] / "deploy" / "routine-30s.toml"
    code = main(["demo", "--stations", "2", "--slots", "2", "--routine", str(routine), "--no-plots",
                 "--time-scale", "1000", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "all units PASS" in text, text
    assert "running line-30s" in text and "runs on the stations' clocks" in text
    records = [load_record(p.read_text()) for p in sorted(out.glob("*/*/calibration.json"))]
    assert len(records) == 4 and {r.routine_name for r in records} == {"line-30s"}
    for r in records:
        assert r.cycle_s is not None and r.cycle_s <= 30.0
        assert r.verification is not None and len(r.verification.poses) == 4 and r.verification.fit_wait_s is not None
