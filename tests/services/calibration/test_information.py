"""The information static poses give eq. 6's full fit: the D-criterion's rise per candidate against adding it,
and what keeps a set of poses from being a design the full model fits."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.calibration.design import field_world
from services.calibration.field import FieldFitter, FieldJob, cross_axis_inflation
from services.calibration.information import FieldSensor, PoseInformation
from shared.kinematics import sensor_to_world
from shared.records import FitFailure
from shared.sensor_model import GainModel, SensorKind

SENSORS = {"accel": FieldSensor(np.array([0.0, 0.0, 1.0]), 9.81, np.full(3, 5.99e-4), np.zeros(3), 0.033),
           "mag": FieldSensor(field_world(70.0), 1.0, np.full(3, 1.87e-3), np.zeros(3), 0.006)}
GRID = [(p, r, t) for p, r, t in itertools.product((0.0, 90.0, 180.0), (-90.0, 0.0, 45.0, 90.0, 180.0),
                                                   (-90.0, -45.0, 0.0, 45.0, 90.0))]
R = np.array([sensor_to_world(*g, np.eye(3)) for g in GRID])
#: Gravity along +-x, +-y, +-z: every axis turned through it, no cross-axis term excited.
AXES_ONLY = [GRID.index(g) for g in [(0.0, 0.0, 0.0), (0.0, 180.0, 0.0), (0.0, 90.0, 0.0), (0.0, -90.0, 0.0),
                                     (0.0, 0.0, 90.0), (0.0, 0.0, -90.0), (90.0, 0.0, 90.0), (90.0, 0.0, -90.0),
                                     (90.0, 90.0, 0.0), (90.0, -90.0, 0.0)]]


def _info(min_dof: int = 6) -> PoseInformation:
    return PoseInformation(SENSORS, R, np.full(len(R), 64.0), min_dof)


def test_each_candidates_gain_is_what_adding_it_raises_the_criterion_by() -> None:
    info = _info()
    chosen = list(range(0, len(GRID), 5))
    samples = [64.0] * len(chosen)
    gains = info.gains(chosen, samples)
    for c in (1, 7, 22, 33):
        assert gains[c] == pytest.approx(info.log_det([*chosen, c], [*samples, 64.0]) - info.log_det(chosen, samples),
                                         rel=1e-6)
    assert np.all(gains >= 0)


def test_poses_along_the_axes_leave_the_cross_axis_terms_out() -> None:
    info = _info()
    short = info.shortfall(AXES_ONLY)
    assert not short.ok and any("variance is" in r for r in short.reasons)
    assert any("need 15" in r for r in short.reasons)  # 10 poses for 9 parameters and 6 degrees of freedom
    # nor can the fitter fit them (as a station records them, with noise)
    s = SENSORS["accel"]
    d = np.einsum("nji,j->ni", R[AXES_ONLY], s.world)
    raw = (s.magnitude * d) / s.gain + np.random.default_rng(1).normal(0.0, 7.0, d.shape)
    job = FieldJob(SensorKind.ACCEL, raw, field=s.magnitude, model=GainModel.FULL)
    (got,) = FieldFitter().fit_outcomes([job])
    assert isinstance(got.result, FitFailure)
    assert np.max(cross_axis_inflation(s.jacobian(R[AXES_ONLY]))) > 1e6


def test_a_grid_with_poses_between_the_axes_is_a_design() -> None:
    info = _info()
    assert info.shortfall(list(range(len(GRID)))).ok
    assert not _info(min_dof=len(GRID)).shortfall(list(range(len(GRID)))).ok  # too few for that many dof


def test_the_span_and_the_coverage_of_every_axis_are_asked_for() -> None:
    info = _info(min_dof=3)
    flat = [i for i, g in enumerate(GRID) if g[2] == 0.0 and g[1] in (0.0, 45.0, 90.0)]  # gravity never along -y
    reasons = info.shortfall(flat).reasons
    assert any(r.startswith("accel y: not turned towards and away") for r in reasons)
    assert any(r.startswith("accel x: the field spans") for r in reasons)
