"""The one-page report and the plots it shows: serial in every title, the product's limits drawn where they
bound what a plot shows, units on every axis, every check with its window and result."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest

from services.results import plots
from services.results.page import PAGE_FILE, unit_page
from services.results.store import RECORD_FILE, ResultStore, draw_plots
from services.results.unit_folder import UnitFolder
from shared.records import CalibrationRecord, FitFailure, LimitCheck, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind
from tests.services.results.units import store_request

CEILING = 0.15  # the accelerometer's residual ceiling in these tests, m/s^2
ANGLE_WINDOW = 1.25  # the gyro x rotation check's window, deg


def _record(serial: str = "IMU-7") -> tuple[CalibrationRecord, dict[str, str]]:
    req = store_request(serial)
    rec = req.record
    accel = rec.accel.model_copy(update={"checks": [  # type: ignore[union-attr]
        LimitCheck(name="max_abs_residual", value=0.03, high=CEILING, passed=True, unit="m/s^2"),
        LimitCheck(name="gain_x", value=6e-4, low=5.3e-4, high=6.7e-4, passed=True, unit="m/s^2 per count")]})
    gyro = rec.gyro.model_copy(update={"checks": [  # type: ignore[union-attr]
        LimitCheck(name="rotation_angle_x", value=2.0, low=-ANGLE_WINDOW, high=ANGLE_WINDOW, passed=False,
                   unit="deg", detail="turned 182 deg by the accel"),
        LimitCheck(name="rotation_angle_z", value=None, passed=None, unit="deg", detail="no mx..mz columns")]})
    unit_checks = [LimitCheck(name="pose_angle_max", value=0.25, high=2.5, passed=True, unit="deg")]
    rec = rec.model_copy(update={"accel": accel, "gyro": gyro, "checks": unit_checks, "verdict": Verdict.FAIL})
    return rec, req.files


class _Rows(HTMLParser):
    """The text of every table row, cell by cell."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: Any) -> None:
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _rows(html: str) -> dict[str, list[str]]:
    parser = _Rows()
    parser.feed(html)
    return {r[0]: r for r in parser.rows if r}


def test_the_page_gives_every_check_with_its_window_and_result() -> None:
    rec, _ = _record()
    html = unit_page(rec, {})
    assert re.search(r"<h1>Unit IMU-7: <span class=\"FAIL\">FAIL</span> \(failed: gyro.rotation_angle_x\)</h1>", html)
    rows = _rows(html)
    assert rows["accel.max_abs_residual"][1:6] == ["0.03", "", "0.15", "m/s^2", "pass"]
    assert rows["accel.gain_x"][1:6] == ["0.0006", "0.00053", "0.00067", "m/s^2 per count", "pass"]
    assert rows["gyro.rotation_angle_x"][1:7] == ["2", "-1.25", "1.25", "deg", "FAIL", "turned 182 deg by the accel"]
    assert rows["gyro.rotation_angle_z"][5:7] == ["not checked", "no mx..mz columns"]
    assert rows["unit.pose_angle_max"][3] == "2.5"
    # gains and biases with their sds, per axis
    assert rows["accelerometer"][3:6] == ["x", "0.0006 ± 2e-07", "0.1 ± 0.002"]  # ± U = 2u
    assert "no plots were drawn" in html


def test_a_refused_sensor_and_a_full_gain_are_shown() -> None:
    rec, _ = _record()
    failure = FitFailure(sensor=SensorKind.MAG, model=GainModel.DIAGONAL, reason="all poses in one plane (z)")
    gyro = rec.gyro
    assert isinstance(gyro, SensorCalibration)
    full = gyro.model_copy(update={"model": GainModel.FULL, "gain": [[0.0153, 2e-5, 0.0], [2e-5, 0.0151, 0.0],
                                                                     [0.0, 0.0, 0.0149]],
                                   "quality": gyro.quality.model_copy(update={"gain_std": [[1e-6] * 3] * 3})})
    rows = _rows(unit_page(rec.model_copy(update={"mag": failure, "gyro": full}), {}))
    assert rows["magnetometer"][2:4] == ["ERROR", "no numbers: all poses in one plane (z)"]
    assert rows["gyroscope"][4].startswith("[0.0153 ± 2e-06, 2e-05 ± 2e-06, 0 ± 2e-06]")  # ± U = 2u


def test_plots_are_linked_beside_the_page_or_embedded() -> None:
    rec, _ = _record()
    png = b"\x89PNG fake"
    linked = unit_page(rec, {"accel.png": png, "gyroX.png": png})
    assert re.findall(r'<img src="([^"]+)"', linked) == ["accel.png", "gyroX.png"]
    embedded = unit_page(rec, {"mag.png": png}, embed=True)
    (src,) = re.findall(r'<img src="data:image/png;base64,([^"]+)"', embedded)
    assert base64.b64decode(src) == png


def test_the_plot_worker_files_the_page_with_the_plots(tmp_path: Path) -> None:
    rec, files = _record()
    store = ResultStore(tmp_path)
    _, unit = store.store(rec, {k: v.encode() for k, v in files.items()}, plots_pending=True)
    assert draw_plots(unit, 9.81, 1.0) == 6
    html = (unit / PAGE_FILE).read_text()
    linked = re.findall(r'<img src="([^"]+)"', html)
    assert linked == ["accel.png", "mag.png", "gyroX.png", "gyroY.png", "gyroZ.png"]
    assert all((unit / name).is_file() for name in linked)
    assert store.verify().problems == []  # filed, digest kept
    store.close()


def test_the_report_of_a_unit_filed_without_plots_draws_them(tmp_path: Path) -> None:
    rec, files = _record()
    store = ResultStore(tmp_path)
    _, unit = store.store(rec, {k: v.encode() for k, v in files.items()})
    store.close()
    assert not list(unit.glob("*.png")) and (unit / RECORD_FILE).is_file()
    html = UnitFolder(unit).page()
    assert len(re.findall(r'<img src="data:image/png;base64,', html)) == 5
    assert not list(unit.glob("*.png")) and not (unit / PAGE_FILE).exists()  # nothing added to the filed unit


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The matplotlib figures the plot functions draw, kept instead of turned into PNGs."""
    drawn: list[Any] = []

    def keep(fig: Any) -> bytes:
        drawn.append(fig)
        return b""

    monkeypatch.setattr(plots, "_png", keep)
    return drawn


def _hlines(ax: Any) -> list[float]:
    return [float(line.get_ydata()[0]) for line in ax.get_lines()
            if len(set(line.get_ydata())) == 1 and list(line.get_xdata()) == [0, 1]]


def test_plots_name_the_serial_draw_the_limits_and_label_every_axis(figures: list[Any]) -> None:
    rec, files = _record("IMU-0042")
    plots.png_plots(rec, files, 9.81, 1.0)
    assert len(figures) == 5
    for fig in figures:
        top, bottom = fig.axes
        assert top.get_title().startswith("IMU-0042 ")
        for ax in (top, bottom):
            assert re.search(r"\(.+\)$", ax.get_ylabel()), ax.get_ylabel()
        assert re.search(r"\(.+\)$", bottom.get_xlabel()), bottom.get_xlabel()
    accel, mag, gyro_x = figures[0], figures[1], figures[2]
    assert sorted(_hlines(accel.axes[1])) == pytest.approx([9.81 - CEILING, 9.81, 9.81 + CEILING])
    assert _hlines(mag.axes[1]) == [1.0]  # no ceiling in this record's magnetometer checks: none drawn
    assert sorted(_hlines(gyro_x.axes[1])) == pytest.approx([180 - ANGLE_WINDOW, 180, 180 + ANGLE_WINDOW])
    assert "failed rotation_angle_x" in gyro_x.axes[0].get_title()
    assert accel.axes[0].get_ylabel() == "calibrated (m/s^2)"
