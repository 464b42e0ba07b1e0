"""``linecal apply`` on a real unit's files: calibrated values in the record's units, refusals with exit 2."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from shared.calibration import gain_and_bias
from shared.datasets import ACCEL_MAG_FILE, COLUMNS, GYRO_FILES, read_columns
from shared.records import FORMAT_VERSION, FitFailure, LimitCheck, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind
from tests.demo_units import ACCEL_FIELD, MAG_FIELD, DemoUnit, demo_unit, full_model_record

__all__ = ["demo_unit"]  # the module-scoped fixture, imported to be found here


def _apply(record: Path, data: Path, out: Path, *extra: str) -> int:
    return main(["apply", str(record), str(data), "--out", str(out), *extra])


def _magnitudes(path: Path, kind: SensorKind) -> np.ndarray:
    return np.asarray(np.linalg.norm(read_columns(path, COLUMNS[kind]), axis=1))


def test_a_units_own_poses_read_the_field_and_other_columns_are_kept(
        demo_unit: DemoUnit, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = demo_unit.unit_dir / ACCEL_MAG_FILE
    out = tmp_path / "calibrated.csv"
    assert _apply(demo_unit.record_path, src, out) == 0
    err = capsys.readouterr().err
    assert "45 row(s)" in err and "accel in m/s^2" in err
    np.testing.assert_allclose(_magnitudes(out, SensorKind.ACCEL), ACCEL_FIELD, rtol=5e-3)
    np.testing.assert_allclose(_magnitudes(out, SensorKind.MAG), MAG_FIELD, rtol=5e-3)
    for kind, m in ((SensorKind.ACCEL, ACCEL_FIELD), (SensorKind.MAG, MAG_FIELD)):
        # the largest deviation from the field is the fit's own largest residual (eq. 6)
        cal = getattr(demo_unit.record, kind.value)
        worst = float(np.max(np.abs(_magnitudes(out, kind) - m)))
        assert worst == pytest.approx(cal.quality.max_abs_residual, rel=1e-6)
    before, after = (list(csv.DictReader(p.open())) for p in (src, out))
    assert [r["roll_deg"] for r in after] == [r["roll_deg"] for r in before]
    assert list(after[0]) == list(before[0])  # same columns, same order


def test_the_gyro_rotation_integrates_to_its_angle(demo_unit: DemoUnit, tmp_path: Path) -> None:
    src = demo_unit.unit_dir / GYRO_FILES[0]
    out = tmp_path / "gx.csv"
    assert _apply(demo_unit.record_path, src, out) == 0
    rate_dps = read_columns(out, ("gx",))[:, 0]
    period_s = float(np.diff(read_columns(src, ("t_s",))[:2, 0])[0])
    bias_dps = np.linspace(rate_dps[0], rate_dps[-1], len(rate_dps))[1:-1]  # eq. 8 from the stationary means
    angle_deg = float(np.sum(rate_dps[1:-1] - bias_dps) * period_s)
    # the angle the gimbal really turned, as the calibrated accelerometer saw gravity turn (not the 180 deg
    # commanded: the servos' pots are off by a few tenths)
    a = read_columns(out, COLUMNS[SensorKind.ACCEL])
    seen = -float(np.degrees(np.unwrap(np.arctan2(a[:, 2], a[:, 1]))[-1] - np.arctan2(a[0, 2], a[0, 1])))
    assert angle_deg == pytest.approx(seen, abs=0.05) and angle_deg == pytest.approx(180.0, abs=1.0)
    # the accelerometer columns of a gyro file are calibrated too: the unit lies still in gravity at first
    assert np.linalg.norm(read_columns(out, COLUMNS[SensorKind.ACCEL])[0]) == pytest.approx(ACCEL_FIELD, rel=5e-3)


def test_a_full_model_record_applies_its_cross_axis_terms(demo_unit: DemoUnit, tmp_path: Path) -> None:
    record = full_model_record(demo_unit)
    assert isinstance(record.accel, SensorCalibration) and record.accel.model is GainModel.FULL
    path = tmp_path / "calibration.json"
    path.write_text(record.model_dump_json())
    src = demo_unit.unit_dir / ACCEL_MAG_FILE
    out = tmp_path / "calibrated.csv"
    assert _apply(path, src, out) == 0
    np.testing.assert_allclose(_magnitudes(out, SensorKind.ACCEL), ACCEL_FIELD, rtol=5e-3)
    np.testing.assert_allclose(_magnitudes(out, SensorKind.MAG), MAG_FIELD, rtol=5e-3)
    for kind, m in ((SensorKind.ACCEL, ACCEL_FIELD), (SensorKind.MAG, MAG_FIELD)):
        cal = getattr(record, kind.value)
        K, b = gain_and_bias(cal)
        raw = read_columns(src, COLUMNS[kind])
        got = read_columns(out, COLUMNS[kind])
        np.testing.assert_allclose(got, np.array([K @ u - b for u in raw]), rtol=1e-12, atol=1e-12 * m)
        # the off-diagonal terms are used: the diagonal alone gives other numbers
        diagonal_only = raw * np.diag(K) - b
        assert np.max(np.abs(got - diagonal_only)) > 2e-4 * m  # the simulated units have ~0.2 % cross-axis terms


def _write(record: object, path: Path) -> Path:
    path.write_text(record.model_dump_json())  # type: ignore[attr-defined]
    return path


def test_an_unknown_format_version_is_refused(demo_unit: DemoUnit, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(demo_unit.record_path.read_text())
    doc["format_version"] = FORMAT_VERSION + 1  # a format a later linecal writes
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "o.csv"
    assert _apply(path, demo_unit.unit_dir / ACCEL_MAG_FILE, out) == 2
    err = capsys.readouterr().err
    assert f"format version {FORMAT_VERSION + 1}" in err and "upgrade linecal" in err and str(path) in err
    assert not out.exists()


def test_a_failed_unit_needs_allow_fail(demo_unit: DemoUnit, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    failed = LimitCheck(name="pose_angle_max", value=9.0, high=2.0, passed=False, unit="deg")
    record = demo_unit.record.model_copy(update={"verdict": Verdict.FAIL, "checks": [failed]})
    path = _write(record, tmp_path / "calibration.json")
    src, out = demo_unit.unit_dir / ACCEL_MAG_FILE, tmp_path / "o.csv"
    assert _apply(path, src, out) == 2
    err = capsys.readouterr().err
    assert "is FAIL" in err and "unit.pose_angle_max" in err and "--allow-fail" in err
    assert not out.exists()
    assert _apply(path, src, out, "--allow-fail") == 0
    assert "FAIL, applied with --allow-fail" in capsys.readouterr().err
    np.testing.assert_allclose(_magnitudes(out, SensorKind.ACCEL), ACCEL_FIELD, rtol=5e-3)


def test_a_sensor_the_record_has_no_calibration_of_is_refused(demo_unit: DemoUnit, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    refused = FitFailure(sensor=SensorKind.GYRO, model=GainModel.DIAGONAL, reason="samples missing from rotation y")
    record = demo_unit.record.model_copy(update={"gyro": refused})
    path = _write(record, tmp_path / "calibration.json")
    out = tmp_path / "o.csv"
    assert _apply(path, demo_unit.unit_dir / GYRO_FILES[1], out, "--allow-fail") == 2
    err = capsys.readouterr().err
    assert "no gyroscope calibration" in err and "samples missing from rotation y" in err
    assert not out.exists()
    # a file without gyro columns does not need one
    assert _apply(path, demo_unit.unit_dir / ACCEL_MAG_FILE, out, "--allow-fail") == 0


def test_a_file_without_raw_columns_is_refused(demo_unit: DemoUnit, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "d.csv"
    data.write_text("t_s,ax,ay\n0,1,2\n")
    assert _apply(demo_unit.record_path, data, tmp_path / "o.csv") == 2
    assert "ax, ay without az" in capsys.readouterr().err
    data.write_text("t_s,temp_c\n0,21\n")
    assert _apply(demo_unit.record_path, data, tmp_path / "o.csv") == 2
    assert "no raw sensor columns" in capsys.readouterr().err
