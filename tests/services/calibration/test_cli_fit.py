"""``linecal fit`` on files, run as a user runs it (through ``main``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from shared.datasets import format_csv
from tests.services.calibration.conftest import GYRO_K, PERIOD_S, static_raw, turning_unit
from tests.services.calibration.test_gyro import T, rotation


def _write(path: Path, cols: dict[str, np.ndarray]) -> Path:
    path.write_text(format_csv(cols))
    return path


@pytest.fixture
def product(tmp_path: Path) -> Path:
    """Limits wide enough for every synthetic unit of this module."""
    path = tmp_path / "product.toml"
    path.write_text('name = "test-unit"\n[accel]\ngain = { low = 1e-4, high = 1e-3 }\n'
                    '[mag]\ngain = { low = 1e-4, high = 1e-2 }\n[gyro]\ngain = { low = 1e-3, high = 0.1 }\n')
    return path


def _gyro_file(path: Path, gyro: np.ndarray, fields: np.ndarray | None = None, period_s: float = PERIOD_S) -> Path:
    cols = {"t_s": np.arange(len(gyro)) * period_s, "gx": gyro[:, 0], "gy": gyro[:, 1], "gz": gyro[:, 2]}
    if fields is not None:
        cols.update({name: fields[:, i] for i, name in enumerate(("ax", "ay", "az", "mx", "my", "mz"))})
    return _write(path, cols)


def test_fit_accel_json(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str],
                        product: Path) -> None:
    K = np.diag([6e-4, 6.1e-4, 5.9e-4])
    raw = static_raw(rng, K, np.array([0.1, 0.0, -0.2]), 9.81)
    f = _write(tmp_path / "accelMagData.csv",
               {"pan_deg": np.zeros(45), "ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    assert main(["fit", "accel", str(f), "--field", "9.81", "--json"]) == 3  # no product: UNRATED
    assert json.loads(capsys.readouterr().out)["verdict"] == "UNRATED"
    assert main(["fit", "accel", str(f), "--field", "9.81", "--json", "--limits", str(product)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["product"] == "test-unit" and doc["product_hash"].startswith("sha256:")
    for key in ("gain", "bias", "bias_raw", "rms", "max_abs_residual", "gain_std", "bias_std", "status",
                "verdict"):
        assert key in doc
    np.testing.assert_allclose(doc["gain"], np.diag(K), rtol=2e-3)
    assert doc["verdict"] == "PASS"


def test_fit_mag_full_table(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str],
                            product: Path) -> None:
    raw = static_raw(rng, np.diag([1e-3, 1e-3, 1e-3]), np.zeros(3), 1.0, n=50)
    f = _write(tmp_path / "m.csv", {"mx": raw[:, 0], "my": raw[:, 1], "mz": raw[:, 2]})
    assert main(["fit", "mag", str(f), "--model", "full", "--limits", str(product)]) == 0
    out = capsys.readouterr().out
    assert "mag calibration, full model: PASS (against product test-unit)" in out and "gain matrix" in out
    assert main(["fit", "mag", str(f)]) == 3
    assert "UNRATED (no product limits given" in capsys.readouterr().out


def test_product_limits_fail_a_gain_outside_the_window(tmp_path: Path, rng: np.random.Generator,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    raw = static_raw(rng, np.diag([6e-4, 6e-4, 6e-4]), np.zeros(3), 9.81)
    f = _write(tmp_path / "a.csv", {"ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    p = tmp_path / "p.toml"
    p.write_text('name = "half"\n[accel]\ngain_nominal = 3.0e-4\ngain_tolerance_rel = 0.1\n')  # 2x too low
    assert main(["fit", "accel", str(f), "--field", "9.81", "--limits", str(p), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    failed = {c["name"] for c in doc["checks"] if c["passed"] is False}
    assert failed == {"gain_x", "gain_y", "gain_z"}
    p.write_text('name = "right"\n[accel]\ngain_nominal = 6.0e-4\ngain_tolerance_rel = 0.1\n')
    assert main(["fit", "accel", str(f), "--field", "9.81", "--limits", str(p)]) == 0


def test_refusal_exits_nonzero_with_reason_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "a.csv", {"ax": np.ones(4), "ay": np.ones(4), "az": np.ones(4)})
    assert main(["fit", "accel", str(f)]) == 2
    assert "4 pose(s) for 6" in capsys.readouterr().err


def test_missing_column_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "a.csv", {"x": np.ones(10)})
    assert main(["fit", "mag", str(f)]) == 2
    assert "no column mx, my, mz" in capsys.readouterr().err


def test_fit_gyro_single_and_three_files(tmp_path: Path, rng: np.random.Generator,
                                         capsys: pytest.CaptureFixture[str], product: Path) -> None:
    K = np.diag([0.0076, 0.0077, 0.0078])
    files = {}
    for a, name in enumerate("xyz"):
        raw = rotation(rng, K, a, 180.0, np.array([10.0, -5.0, 2.0]), np.zeros(3), noise=1.0)
        files[name] = _write(tmp_path / f"gyro{name.upper()}Data.csv",
                             {"gx": raw[:, 0], "gy": raw[:, 1], "gz": raw[:, 2]})
    assert main(["fit", "gyro", str(files["y"]), "--axis", "y", "--period-s", str(T), "--json",
                 "--limits", str(product)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gain"][0] is None and doc["gain"][1] == pytest.approx(0.0077, rel=1e-3)
    # without accelerometer and magnetometer columns the cross-check is reported as not done
    (cross,) = [c for c in doc["checks"] if c["name"] == "rotation_angle_y"]
    assert cross["passed"] is None and "ax..mz" in cross["detail"]
    args = ["fit", "gyro", "--x", str(files["x"]), "--y", str(files["y"]), "--z", str(files["z"]),
            "--period-s", str(T), "--json", "--limits", str(product)]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(doc["gain"], np.diag(K), rtol=1e-3)
    assert main([*args, "--model", "full"]) == 0
    assert np.array(json.loads(capsys.readouterr().out)["gain"]).shape == (3, 3)


def test_gyro_file_without_axis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "g.csv", {"gx": np.ones(5), "gy": np.ones(5), "gz": np.ones(5)})
    assert main(["fit", "gyro", str(f), "--period-s", "0.01"]) == 2
    assert "--axis" in capsys.readouterr().err


@pytest.mark.parametrize("axis", ["x", "z"])
def test_gyro_cross_check_catches_a_rotation_that_stopped_short(
        tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str], product: Path,
        axis: str) -> None:
    a = "xyz".index(axis)
    good = _gyro_file(tmp_path / "good.csv", *turning_unit(rng, a, 180.0))
    assert main(["fit", "gyro", str(good), "--axis", axis, "--limits", str(product), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # the turn measured from the field's trace alone (no static poses beside the file): within its stated u
    assert abs(doc["gain"][a] - GYRO_K[a, a]) <= 2 * doc["gain_std"][a] < 0.02 * GYRO_K[a, a]
    (cross,) = [c for c in doc["checks"] if c["name"] == f"rotation_angle_{axis}"]
    assert cross["passed"] is True and abs(cross["value"]) < 1.0
    assert ("mag" if axis == "z" else "accel") in cross["detail"]
    # Really turned 150 deg while 180 is claimed: eq. 7 alone gives a gain 20 % high and calls it exact.
    short = _gyro_file(tmp_path / "short.csv", *turning_unit(rng, a, 150.0))
    assert main(["fit", "gyro", str(short), "--axis", axis, "--limits", str(product)]) == 1
    assert f"FAIL rotation_angle_{axis} = -" in capsys.readouterr().out
    assert main(["fit", "gyro", str(short), "--axis", axis, "--limits", str(product), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    (cross,) = [c for c in doc["checks"] if c["name"] == f"rotation_angle_{axis}"]
    assert cross["passed"] is False and cross["value"] == pytest.approx(-30.0, abs=3.0)
    # eq. 7 with the angle the field measured: the gain stays right although the rig turned 30 deg short
    assert abs(doc["gain"][a] - GYRO_K[a, a]) <= 2 * doc["gain_std"][a]


def test_gyro_period_against_the_files_clock(tmp_path: Path, rng: np.random.Generator,
                                             capsys: pytest.CaptureFixture[str], product: Path) -> None:
    f = _gyro_file(tmp_path / "g.csv", *turning_unit(rng, 0, 180.0))
    assert main(["fit", "gyro", str(f), "--axis", "x", "--period-s", str(PERIOD_S * 1.02)]) == 2
    err = capsys.readouterr().err
    assert "disagrees with the t_s column" in err and "2.0 %" in err
    assert main(["fit", "gyro", str(f), "--axis", "x", "--period-s", str(PERIOD_S * 1.005),
                 "--limits", str(product)]) == 0
    bare = _write(tmp_path / "bare.csv", {"gx": np.ones(5), "gy": np.ones(5), "gz": np.ones(5)})
    assert main(["fit", "gyro", str(bare), "--axis", "x"]) == 2
    assert "--period-s" in capsys.readouterr().err


def test_gyro_file_of_another_axis_is_refused_naming_it(tmp_path: Path, rng: np.random.Generator,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    f = _gyro_file(tmp_path / "g.csv", *turning_unit(rng, 0, 180.0))
    assert main(["fit", "gyro", str(f), "--axis", "y"]) == 2
    assert "rotates about x, not y" in capsys.readouterr().err


@pytest.mark.parametrize("field", ["0", "-9.81", "nan"])
def test_field_must_be_positive(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str],
                                field: str) -> None:
    raw = static_raw(rng, np.diag([6e-4, 6e-4, 6e-4]), np.zeros(3), 9.81)
    f = _write(tmp_path / "a.csv", {"ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    assert main(["fit", "accel", str(f), "--field", field]) == 2
    assert "must be a positive number" in capsys.readouterr().err


def test_range_as_the_readme_writes_it_and_bad_files(tmp_path: Path, rng: np.random.Generator,
                                                     capsys: pytest.CaptureFixture[str], product: Path) -> None:
    raw = static_raw(rng, np.diag([6e-4, 6e-4, 6e-4]), np.zeros(3), 9.81)
    f = _write(tmp_path / "a.csv", {"ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    assert main(["fit", "accel", str(f), "--field", "9.81", "--range", "-32768:32767", "--limits", str(product)]) == 0
    capsys.readouterr()
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"ax,ay,az\n\xff\xfe\x00\x01\n")
    assert main(["fit", "accel", str(binary)]) == 2
    assert "is not UTF-8 text" in capsys.readouterr().err
    bad = tmp_path / "p.toml"
    bad.write_text('name = "x"\n[accel]\ngain_nominal = -1\n')
    assert main(["fit", "accel", str(f), "--limits", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "accel.gain_nominal" in err and "http" not in err


def test_table_columns_say_their_units(tmp_path: Path, rng: np.random.Generator,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    raw = static_raw(rng, np.diag([6e-4, 6e-4, 6e-4]), np.zeros(3), 9.81)
    f = _write(tmp_path / "a.csv", {"ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    assert main(["fit", "accel", str(f), "--field", "9.81"]) == 3
    header = capsys.readouterr().out.splitlines()[1].split()
    assert " ".join(header) == ("axis gain (m/s^2/count) U (m/s^2/count) bias (m/s^2) U (m/s^2) "
                                "bias raw (counts)")
    raw = static_raw(rng, np.diag([1e-3, 1e-3, 1e-3]), np.zeros(3), 1.0, n=50)
    f = _write(tmp_path / "m.csv", {"mx": raw[:, 0], "my": raw[:, 1], "mz": raw[:, 2]})
    assert main(["fit", "mag", str(f)]) == 3
    out = capsys.readouterr().out
    assert "gain (field/count)" in out and "field: field units (1 = local field magnitude)" in out


def test_the_gyro_bias_has_an_uncertainty_in_words_and_in_json(tmp_path: Path, rng: np.random.Generator,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    raw = rotation(rng, np.diag([0.0076, 0.0077, 0.0078]), 0, 180.0, np.array([10.0, -5.0, 2.0]), np.zeros(3),
                   noise=1.0)
    f = _write(tmp_path / "gx.csv", {"gx": raw[:, 0], "gy": raw[:, 1], "gz": raw[:, 2]})
    assert main(["fit", "gyro", str(f), "--axis", "x", "--period-s", str(T)]) == 3
    out = capsys.readouterr().out
    assert "NaN" not in out
    row_x = next(line for line in out.splitlines() if line.strip().startswith("x "))
    assert "measured" not in row_x  # the bias sd cell holds a number
    assert main(["fit", "gyro", str(f), "--axis", "x", "--period-s", str(T), "--json"]) == 3
    doc = json.loads(capsys.readouterr().out)
    assert doc["bias_std"][0] is not None and doc["bias_std"][0] > 0 and "NaN" not in doc["note"]


@pytest.mark.parametrize(("text", "says"), [("", "empty"), ("x,y\n1,2\n", "no column mx, my, mz")])
def test_json_answers_an_error_object_for_a_bad_file(tmp_path: Path, text: str, says: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "m.csv"
    f.write_text(text)
    assert main(["fit", "mag", str(f), "--json"]) == 2
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert set(doc) == {"error"} and says in doc["error"]
    assert captured.err.strip() == f"linecal fit: {doc['error']}"
    assert main(["fit", "mag", str(f)]) == 2
    assert capsys.readouterr().out == ""  # without --json stdout stays empty
