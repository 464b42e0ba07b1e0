"""A line whose solver is given a site: the accelerometer is fitted to the site's gravity (eq. 6's ``m``)
and the record names the site and the value, end to end through a simulated station, the solver and the
results service."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from linecal.inprocess import InProcessLine
from services.solver.fitting import BatchFitter, FitSettings
from shared.records import SensorCalibration
from shared.site import Site
from tests.conftest import free_endpoint
from tests.line.helpers import acked, records, reports


def test_the_solver_fits_to_the_sites_gravity_and_the_record_names_it(
        tmp_path: Path, fitter_for: Callable[[FitSettings], BatchFitter]) -> None:
    site = Site(latitude_deg=60.0, altitude_m=100.0)
    g = site.gravity_mps2()  # 9.8188: the simulated units live in 9.81 m/s^2, so their gains read g / 9.81
    line = InProcessLine(tmp_path / "results", fit=FitSettings(site=site), plots=False, endpoint=free_endpoint(),
                         fitter_for=fitter_for)
    try:
        line.add_station("g1", slots=1, time_scale=25.0, seed=5)
        line.run_all()
        assert all(r.status == "fitted" for r in reports(line, 1).values())
        acked(line, 1)
        (record,) = records(tmp_path / "results")
        assert record.site is not None and record.site.latitude_deg == 60.0
        assert record.site.gravity_mps2 == round(g, 6)
        world = line.stations["g1"].world
        assert world is not None
        accel = record.accel
        assert isinstance(accel, SensorCalibration)
        ratio = np.array(accel.gain_diagonal(), dtype=float) / np.diag(world.truth[record.slot].accel.K)
        # the gains recover the truth to a few 1e-4; the site's gravity moves them by 8.9e-4
        np.testing.assert_allclose(ratio, g / 9.81, rtol=3e-4)
    finally:
        line.close()
