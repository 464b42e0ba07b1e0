"""The apply API on records made by hand: eq. 1 exactly, with a general 3x3 gain, and its refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.calibration import apply, apply_csv, apply_sensor, parse_calibration
from shared.errors import DataError
from shared.records import SensorCalibration
from tests.services.results.units import store_request

# a general (not symmetric) gain: a transposed matrix gives other numbers
K = np.array([[2e-3, 1e-5, -3e-5], [4e-5, 3e-3, 2e-5], [-1e-5, 5e-5, 4e-3]])
B = np.array([0.1, -0.2, 0.3])


def _full(cal: SensorCalibration) -> SensorCalibration:
    q = cal.quality.model_copy(update={"gain_std": [[1e-7] * 3] * 3})
    return cal.model_copy(update={"model": "full", "gain": K.tolist(), "bias": B.tolist(), "quality": q})


def test_eq1_with_a_full_gain_row_by_row() -> None:
    record = store_request("U1").record
    cal = _full(record.gyro)  # type: ignore[arg-type]
    raw = np.array([[100.0, -200.0, 300.0], [0.0, 0.0, 0.0], [-5.0, 7.0, 11.0]])
    got = apply_sensor(cal, raw)
    want = np.array([[sum(K[i, j] * u[j] for j in range(3)) - B[i] for i in range(3)] for u in raw])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(apply_sensor(cal, raw[0]), want[0], rtol=1e-14)  # one sample


def test_eq1_with_a_diagonal_gain() -> None:
    record = store_request("U1").record
    raw = np.array([[1000.0, 2000.0, -3000.0]])
    got = apply(record, "accel", raw)
    np.testing.assert_allclose(got, [[6e-4 * 1000 - 0.1, 6e-4 * 2000 + 0.2, -6e-4 * 3000 - 0.05]], rtol=1e-14)


def test_an_axis_not_fitted_and_a_wrong_shape_are_refused() -> None:
    record = store_request("U1").record
    cal = record.accel.model_copy(update={"gain": [6e-4, None, 6e-4]})  # type: ignore[union-attr]
    with pytest.raises(DataError, match="no gain or bias for axis y"):
        apply_sensor(cal, np.zeros((2, 3)))
    with pytest.raises(DataError, match=r"rows of 3 counts .* shape \(2, 2\)"):
        apply(record, "accel", np.zeros((2, 2)))


def test_records_of_other_formats_and_versions_are_refused() -> None:
    doc = json.loads(store_request("U1").record.model_dump_json())
    assert parse_calibration(json.dumps(doc)).unit_serial == "U1"
    for version in (1, 2, 3, 4, 5, 6):
        assert parse_calibration(json.dumps({**doc, "format_version": version})).format_version == version
    with pytest.raises(DataError, match="format version 7 is not known"):
        parse_calibration(json.dumps({**doc, "format_version": 7}), "x.json")
    with pytest.raises(DataError, match="not a linecal calibration record"):
        parse_calibration(json.dumps({**doc, "format": "imucal"}))
    with pytest.raises(DataError, match=r"x.json: not a valid calibration record \(accel"):
        parse_calibration(json.dumps({**doc, "accel": {"sensor": "accel"}}), "x.json")


def test_csv_rows_keep_their_other_cells_and_a_bad_number_names_its_row() -> None:
    record = store_request("U1").record
    text = "note,ax,ay,az\nfirst,1000,0,0\n\nsecond,0,1000,0\n"
    applied = apply_csv(record, text)
    lines = applied.text.splitlines()
    assert lines[0] == "note,ax,ay,az" and lines[1].startswith("first,") and lines[2] == ""
    assert [float(v) for v in lines[3].split(",")[1:]] == pytest.approx([-0.1, 0.6 + 0.2, -0.05])
    assert applied.rows == 2 and [k.value for k in applied.sensors] == ["accel"]
    with pytest.raises(DataError, match="data row 2 has no number"):
        apply_csv(record, "ax,ay,az\n1,2,3\n1,x,3\n")
