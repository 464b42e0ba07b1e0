"""``linecal fit`` on files, run as a user runs it (through ``main``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from shared.datasets import format_csv
from tests.services.calibration.conftest import static_raw
from tests.services.calibration.test_gyro import T, rotation


def _write(path: Path, cols: dict[str, np.ndarray]) -> Path:
    path.write_text(format_csv(cols))
    return path


def test_fit_accel_json(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]) -> None:
    K = np.diag([6e-4, 6.1e-4, 5.9e-4])
    raw = static_raw(rng, K, np.array([0.1, 0.0, -0.2]), 9.81)
    f = _write(tmp_path / "accelMagData.csv",
               {"pan_deg": np.zeros(45), "ax": raw[:, 0], "ay": raw[:, 1], "az": raw[:, 2]})
    assert main(["fit", "accel", str(f), "--field", "9.81", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("gain", "bias", "bias_raw", "rms", "max_abs_residual", "gain_std", "bias_std", "status",
                "verdict"):
        assert key in doc
    np.testing.assert_allclose(doc["gain"], np.diag(K), rtol=2e-3)
    assert doc["verdict"] == "PASS"


def test_fit_mag_full_table(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]) -> None:
    raw = static_raw(rng, np.diag([1e-3, 1e-3, 1e-3]), np.zeros(3), 1.0, n=50)
    f = _write(tmp_path / "m.csv", {"mx": raw[:, 0], "my": raw[:, 1], "mz": raw[:, 2]})
    assert main(["fit", "mag", str(f), "--model", "full"]) == 0
    out = capsys.readouterr().out
    assert "mag calibration, full model: PASS" in out and "gain matrix" in out


def test_refusal_exits_nonzero_with_reason_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "a.csv", {"ax": np.ones(4), "ay": np.ones(4), "az": np.ones(4)})
    assert main(["fit", "accel", str(f)]) == 2
    assert "4 pose(s) for 6" in capsys.readouterr().err


def test_missing_column_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "a.csv", {"x": np.ones(10)})
    assert main(["fit", "mag", str(f)]) == 2
    assert "no column mx, my, mz" in capsys.readouterr().err


def test_fit_gyro_single_and_three_files(tmp_path: Path, rng: np.random.Generator,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    K = np.diag([0.0076, 0.0077, 0.0078])
    files = {}
    for a, name in enumerate("xyz"):
        raw = rotation(rng, K, a, 180.0, np.array([10.0, -5.0, 2.0]), np.zeros(3), noise=1.0)
        files[name] = _write(tmp_path / f"gyro{name.upper()}Data.csv",
                             {"gx": raw[:, 0], "gy": raw[:, 1], "gz": raw[:, 2]})
    assert main(["fit", "gyro", str(files["y"]), "--axis", "y", "--period-s", str(T), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gain"][0] is None and doc["gain"][1] == pytest.approx(0.0077, rel=1e-3)
    args = ["fit", "gyro", "--x", str(files["x"]), "--y", str(files["y"]), "--z", str(files["z"]),
            "--period-s", str(T), "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(doc["gain"], np.diag(K), rtol=1e-3)
    assert main([*args, "--model", "full"]) == 0
    assert np.array(json.loads(capsys.readouterr().out)["gain"]).shape == (3, 3)


def test_gyro_file_without_axis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path / "g.csv", {"gx": np.ones(5), "gy": np.ones(5), "gz": np.ones(5)})
    assert main(["fit", "gyro", str(f), "--period-s", "0.01"]) == 2
    assert "--axis" in capsys.readouterr().err
