"""The report's methods on a real recording, against imucal's own Ferraris calibration of the same file.

imucal's rotations are -360 deg; its gyro and accelerometer gains are ``1/diag(K_g)`` and ``1/diag(K_a)``
in our convention, and its ``b_a`` is our ``bias_raw``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob, GyroRotation
from shared.datasets import parse_columns
from shared.records import SensorCalibration
from shared.sensor_model import GainModel, SensorKind

DATA = Path(__file__).parents[2] / "data" / "imucal-ferraris"
FS_HZ = 102.4
STILL_S = 2.0  # the report's stationary means: 2 s before and after each rotation
FACES = ("x_p", "x_a", "y_p", "y_a", "z_p", "z_a")


@pytest.fixture(scope="module")
def session() -> tuple[np.ndarray, np.ndarray, dict[str, dict[str, int]]]:
    text = (DATA / "example_ferraris_session.csv").read_text()
    gyr = parse_columns(text, ("gyr_x", "gyr_y", "gyr_z"), "ferraris")
    acc = parse_columns(text, ("acc_x", "acc_y", "acc_z"), "ferraris")
    sections = json.loads((DATA / "example_ferraris_session_list.json").read_text())
    return gyr, acc, sections


@pytest.fixture(scope="module")
def imucal_reference() -> object:
    pd = pytest.importorskip("pandas")
    imucal = pytest.importorskip("imucal")
    df = pd.read_csv(DATA / "example_ferraris_session.csv", header=0, index_col=0)
    sections = pd.read_json(DATA / "example_ferraris_session_list.json").T
    regions = imucal.ferraris_regions_from_section_list(df, sections)
    return imucal.FerrarisCalibration().compute(regions, FS_HZ, "m/s^2", "deg/s")


def _rotation(gyr: np.ndarray, start: int, end: int) -> np.ndarray:
    w = int(STILL_S * FS_HZ)
    return np.vstack([gyr[start - w:start].mean(axis=0), gyr[start:end], gyr[end:end + w].mean(axis=0)])


def test_gyro_gain_per_rotation_agrees_with_imucal(session, imucal_reference) -> None:  # type: ignore[no-untyped-def]
    gyr, _, sections = session
    reference = 1 / np.diag(imucal_reference.K_g)
    for axis, name in enumerate(("x_rot", "y_rot", "z_rot")):
        raw = _rotation(gyr, sections[name]["start"], sections[name]["end"])
        res = GyroFitter().fit([GyroJob({axis: GyroRotation(raw, -360.0, 1 / FS_HZ)})])[0]
        assert isinstance(res, SensorCalibration), getattr(res, "reason", "")
        assert res.gain[axis] == pytest.approx(reference[axis], rel=2e-3)


def test_accelerometer_on_the_six_faces_agrees_with_imucal(session, imucal_reference) -> None:  # type: ignore[no-untyped-def]
    _, acc, sections = session
    means = np.array([acc[sections[f]["start"]:sections[f]["end"]].mean(axis=0) for f in FACES])
    res = FieldFitter().fit([FieldJob(SensorKind.ACCEL, means, field=9.81, model=GainModel.DIAGONAL)])[0]
    assert isinstance(res, SensorCalibration), getattr(res, "reason", "")
    np.testing.assert_allclose(res.gain, 1 / np.diag(imucal_reference.K_a), rtol=1e-3)
    np.testing.assert_allclose(res.bias_raw, imucal_reference.b_a, atol=0.005)
