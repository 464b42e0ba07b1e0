"""Records are immutable, versioned, and loaders refuse what they do not know."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from shared.errors import DataError
from shared.records import (
    CalibrationRecord,
    FitFailure,
    FitQuality,
    SensorCalibration,
    Verdict,
    load_record,
)
from shared.sensor_model import GainModel, SensorKind, bias_raw, calibrate


def _cal(kind: SensorKind, verdict: Verdict = Verdict.PASS) -> SensorCalibration:
    q = FitQuality(n_samples=45, rms=0.01, max_abs_residual=0.02, gain_std=[1e-6, float("nan"), 1e-6],
                   bias_std=[0.01] * 3, solver_status="Solve_Succeeded", iterations=1, residual_unit="m/s^2")
    return SensorCalibration(sensor=kind, model=GainModel.DIAGONAL, gain=[1.0, 1.0, 1.0], bias=[0.0] * 3,
                             bias_raw=[0.0] * 3, output_unit="m/s^2", quality=q, verdict=verdict)


def _record(**kw: object) -> CalibrationRecord:
    args: dict[str, object] = dict(
        unit_serial="U1", station="g1", line="l", run_id="r1", slot=0, started_at="a", ended_at="b",
        routine_name="madgwick-2010", routine_hash="sha256:0", software_version="1", solver_version="1",
        accel=_cal(SensorKind.ACCEL), mag=_cal(SensorKind.MAG),
        gyro=FitFailure(sensor=SensorKind.GYRO, model=GainModel.DIAGONAL, reason="no rotation"),
        verdict=Verdict.ERROR)
    args.update(kw)
    return CalibrationRecord(**args)  # type: ignore[arg-type]


def test_round_trip_and_unknown_uncertainty_is_null() -> None:
    rec = _record()
    text = rec.model_dump_json()
    assert json.loads(text)["accel"]["quality"]["gain_std"][1] is None
    assert load_record(text) == rec
    with pytest.raises(ValidationError):
        rec.unit_serial = "other"  # type: ignore[misc]


def test_loader_refuses_other_formats_and_versions() -> None:
    doc = json.loads(_record().model_dump_json())
    with pytest.raises(DataError, match="version 7 is not known"):
        load_record(json.dumps({**doc, "format_version": 7}))
    with pytest.raises(DataError, match="not a linecal calibration record"):
        load_record(json.dumps({**doc, "format": "imucal"}))
    with pytest.raises(DataError, match="not JSON"):
        load_record("{")


def test_an_unsigned_record_says_so_and_an_older_one_is_written_as_it_was() -> None:
    doc = json.loads(_record().model_dump_json())
    assert doc["format_version"] == 6 and doc["signature"] is None  # unsigned, and saying so
    older = {k: v for k, v in doc.items() if k != "signature"} | {"format_version": 5}
    assert "signature" not in json.loads(load_record(json.dumps(older)).model_dump_json())


def test_overall_verdict() -> None:
    p, f = _cal(SensorKind.ACCEL), _cal(SensorKind.MAG, Verdict.FAIL)
    err = FitFailure(sensor=SensorKind.GYRO, model=GainModel.DIAGONAL, reason="x")
    assert CalibrationRecord.overall([p, p, p]) is Verdict.PASS
    assert CalibrationRecord.overall([p, f, p]) is Verdict.FAIL
    assert CalibrationRecord.overall([p, f, err]) is Verdict.ERROR


def test_sensor_model_eq1_and_bias_raw() -> None:
    K = [[2.0, 0.1, 0.0], [0.1, 3.0, 0.0], [0.0, 0.0, 4.0]]
    b = [1.0, 2.0, 3.0]
    B = bias_raw(K, b)
    assert calibrate([B], K, b)[0].tolist() == pytest.approx([0.0, 0.0, 0.0])
    assert calibrate([[1.0, 1.0, 1.0]], [2.0, 3.0, 4.0], b).tolist() == [[1.0, 1.0, 1.0]]
