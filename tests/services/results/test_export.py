"""Exports for firmware: the C header compiles and a program built with it prints the record's numbers;
the JSON and CSV exports carry the same numbers."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from services.results.export import ExportFormat, c_header, c_identifier, compact_json, csv_table, export_name
from shared.calibration import gain_and_bias
from shared.records import FORMAT_VERSION, CalibrationRecord, FitFailure, SensorCalibration
from shared.sensor_model import GainModel, SensorKind
from tests.services.results.units import store_request

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler (cc)")

CC_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
SENSORS = ("accel", "mag", "gyro")
# a general 3x3 gyro gain (the full gyro model is not symmetric): a transposed export gives other numbers
GYRO_K = [[0.0153, 2e-5, -4e-5], [3e-5, 0.0151, 1e-5], [-2e-5, 5e-5, 0.0149]]


def _full_gyro(record: CalibrationRecord) -> CalibrationRecord:
    gyro = record.gyro
    assert isinstance(gyro, SensorCalibration)
    q = gyro.quality.model_copy(update={"gain_std": [[1e-6] * 3] * 3})
    return record.model_copy(update={"gyro": gyro.model_copy(update={
        "model": GainModel.FULL, "gain": GYRO_K, "bias": [0.5, -0.25, 1.5], "quality": q})})


def _records() -> list[CalibrationRecord]:
    plain = store_request("SIM-gimbal-01-000-0").record
    accel = plain.accel.model_copy(update={"gain": [6.1e-4, 5.9e-4, 6.3e-4]})  # type: ignore[union-attr]
    plain = plain.model_copy(update={"accel": accel})
    odd = _full_gyro(store_request("9.unit-A_b").record)  # starts with a digit, has '.' and '-'
    refused = FitFailure(sensor=SensorKind.GYRO, model=GainModel.DIAGONAL, reason='no rotation "z" */ recorded')
    no_gyro = store_request("U3").record.model_copy(update={"gyro": refused, "station": "st */ evil\nline"})
    return [plain, odd, no_gyro]


def _program(records: list[CalibrationRecord], headers: list[Path]) -> str:
    """A C program printing every number of every header, one ``serial sensor kind i j value`` per line."""
    body = []
    for rec in records:
        p = f"linecal_{c_identifier(rec.unit_serial)}"
        m = f"LINECAL_{c_identifier(rec.unit_serial).upper()}"
        body.append(f'    printf("%s serial %d\\n", {p}_serial, {m}_FORMAT_VERSION);')
        for s in SENSORS:
            body.append(f"#if {m}_HAS_{s.upper()}")
            body.append(f'    for (i = 0; i < 3; i++) {{ for (j = 0; j < 3; j++) printf("%s {s} gain %d %d %.9g\\n", '
                        f"{p}_serial, i, j, (double){p}_{s}.gain[i][j]);")
            body.append(f'        printf("%s {s} bias %d 0 %.9g\\n", {p}_serial, i, (double){p}_{s}.bias[i]); }}')
            body.append("#endif")
    includes = "".join(f'#include "{h.name}"\n' for h in headers)
    return (f"#include <stdio.h>\n{includes}int main(void) {{\n    int i, j;\n    (void)i; (void)j;\n"
            + "\n".join(body) + "\n    return 0;\n}\n")


def compiled_numbers(records: list[CalibrationRecord], headers: list[Path], work: Path) -> dict[str, float]:
    """Compile the headers alone (``cc -c``) and in a program that prints their numbers; run it."""
    for h in headers:
        subprocess.run(["cc", *CC_FLAGS, "-c", str(h), "-o", str(work / (h.stem + ".o"))], check=True,
                       capture_output=True, text=True, timeout=60)
    src = work / "print_calibration.c"
    src.write_text(_program(records, headers))
    exe = work / "print_calibration"
    built = subprocess.run(["cc", *CC_FLAGS, str(src), "-o", str(exe)], capture_output=True, text=True, timeout=60)
    assert built.returncode == 0, built.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=True, timeout=30)
    out: dict[str, float] = {}
    for line in run.stdout.splitlines():
        parts = line.split()
        if parts[1] == "serial":
            out[f"{parts[0]} format_version"] = float(parts[2])
        else:
            out[" ".join(parts[:5])] = float(parts[5])
    return out


def assert_numbers_equal_the_records(records: list[CalibrationRecord], numbers: dict[str, float]) -> None:
    expected: dict[str, float] = {}
    for rec in records:
        expected[f"{rec.unit_serial} format_version"] = rec.format_version
        for s in SENSORS:
            cal = getattr(rec, s)
            if not isinstance(cal, SensorCalibration):
                continue
            K, b = gain_and_bias(cal)
            for i in range(3):
                expected[f"{rec.unit_serial} {s} bias {i} 0"] = float(np.float32(b[i]))
                for j in range(3):
                    expected[f"{rec.unit_serial} {s} gain {i} {j}"] = float(np.float32(K[i, j]))
    assert numbers.keys() == expected.keys()
    # 9 significant digits round-trip a float exactly: equal as floats, not merely close
    wrong = {k: (numbers[k], v) for k, v in expected.items() if np.float32(numbers[k]) != np.float32(v)}
    assert not wrong, wrong


def _write_headers(records: list[CalibrationRecord], work: Path) -> list[Path]:
    paths = []
    for rec in records:
        path = work / export_name(rec, ExportFormat.C_HEADER)
        path.write_text(c_header(rec, "9.9.9"))
        paths.append(path)
    return paths


def test_c_headers_compile_and_hold_the_records_numbers(tmp_path: Path) -> None:
    records = _records()
    headers = _write_headers(records, tmp_path)
    numbers = compiled_numbers(records, headers, tmp_path)
    assert_numbers_equal_the_records(records, numbers)
    assert numbers["9.unit-A_b gyro gain 0 2"] == pytest.approx(-4e-5)  # row 0, column 2: not transposed
    text = headers[0].read_text()
    assert "unit SIM-gimbal-01-000-0" in text and "calibrated 2025-01-01T00:01:36" in text
    assert f"record format linecal.calibration version {FORMAT_VERSION}" in text
    assert "HAS_GYRO 0" in headers[2].read_text() and "no rotation" in headers[2].read_text()


def test_a_gain_exported_2x_wrong_is_caught(tmp_path: Path) -> None:
    records = _records()[:1]
    (header,) = _write_headers(records, tmp_path)
    gain = records[0].accel.gain[1]  # type: ignore[union-attr]
    literal = f"{gain:.9g}f"
    text = header.read_text()
    assert text.count(literal) == 1
    header.write_text(text.replace(literal, f"{2 * gain:.9g}f"))  # type: ignore[operator]
    numbers = compiled_numbers(records, [header], tmp_path)
    with pytest.raises(AssertionError, match="accel gain 1 1"):
        assert_numbers_equal_the_records(records, numbers)


def test_identifiers_are_c_identifiers_whatever_the_serial() -> None:
    for serial in ("9.unit-A_b", "a", "IMU-0042", "x" * 64):
        assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", f"linecal_{c_identifier(serial)}")
    assert c_identifier("IMU-0042.b") == "IMU_0042_b"


def test_json_and_csv_exports_carry_the_same_numbers() -> None:
    for rec in _records():
        doc = json.loads(compact_json(rec, "9.9.9"))
        assert doc["unit_serial"] == rec.unit_serial and doc["record_format_version"] == rec.format_version
        assert doc["calibrated_at"] == rec.ended_at
        rows = list(csv.DictReader(io.StringIO(csv_table(rec))))
        for s in SENSORS:
            cal = getattr(rec, s)
            if not isinstance(cal, SensorCalibration):
                assert doc["sensors"][s]["calibrated"] is False and "no rotation" in doc["sensors"][s]["reason"]
                assert not [r for r in rows if r["sensor"] == s]
                continue
            K, b = gain_and_bias(cal)
            assert doc["sensors"][s]["gain"] == K.tolist() and doc["sensors"][s]["bias"] == b.tolist()
            mine = [r for r in rows if r["sensor"] == s]
            assert [r["axis"] for r in mine] == ["x", "y", "z"]
            got = np.array([[float(r[f"gain_{a}"]) for a in "xyz"] for r in mine])
            np.testing.assert_array_equal(got, K)
            np.testing.assert_array_equal([float(r["bias"]) for r in mine], b)
            assert all(r["output_unit"] == cal.output_unit for r in mine)


def test_two_serials_with_one_identifier_cannot_be_mixed_up_silently(tmp_path: Path) -> None:
    records = [store_request(serial).record for serial in ("A-1", "A.1")]
    headers = []
    for i, rec in enumerate(records):
        headers.append(tmp_path / f"h{i}.h")
        headers[-1].write_text(c_header(rec, "9.9.9"))
    src = tmp_path / "both.c"
    src.write_text('#include "h0.h"\n#include "h1.h"\nint main(void) { return linecal_A_1_serial[0] != 0; }\n')
    built = subprocess.run(["cc", *CC_FLAGS, str(src), "-o", str(tmp_path / "both")], capture_output=True,
                           text=True, timeout=60)
    assert built.returncode != 0 and "redefinition" in built.stderr
