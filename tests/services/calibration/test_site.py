"""The site: WGS84 normal gravity with the free-air correction as eq. 6's accelerometer ``m``, the World
Magnetic Model's field, the solver's settings taking gravity from the site and records naming it."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from pydantic import ValidationError

from services.solver.fitting import FitSettings
from shared.records import CalibrationRecord, FitFailure, Verdict, load_record
from shared.sensor_model import GainModel, SensorKind
from shared.site import Site


@pytest.mark.parametrize(("latitude_deg", "gravity_mps2"), [(0.0, 9.7803), (60.0, 9.8191), (-60.0, 9.8191)])
def test_normal_gravity_at_sea_level(latitude_deg: float, gravity_mps2: float) -> None:
    assert Site(latitude_deg=latitude_deg).gravity_mps2() == pytest.approx(gravity_mps2, abs=1e-4)


def test_free_air_correction_per_metre() -> None:
    low, high = Site(latitude_deg=45.0), Site(latitude_deg=45.0, altitude_m=1000.0)
    assert low.gravity_mps2() - high.gravity_mps2() == pytest.approx(3.086e-3, rel=1e-9)


def test_wmm_field_at_known_places() -> None:
    # London at the start of 2025: inclination about 66.5 deg (the UK's is 66-70 deg; the report's 70 deg
    # is further north); WMM2025's own test point 80 N 0 E, 2025.0: declination 1.28 deg.
    london = Site(latitude_deg=51.5074, longitude_deg=-0.1278, date=dt.date(2025, 1, 1)).magnetic_field()
    assert london.inclination_deg == pytest.approx(66.5, abs=1.0)
    assert london.model == "WMM-2025"
    north = Site(latitude_deg=80.0, date=dt.date(2025, 1, 1)).magnetic_field()
    assert north.declination_deg == pytest.approx(1.28, abs=0.01)
    # the magnetic equator passes south of the Gulf of Guinea: the field points up at 0 N 0 E
    assert Site(latitude_deg=0.0, date=dt.date(2026, 6, 1)).magnetic_field().inclination_deg < -20


def test_a_date_outside_the_model_is_refused_with_its_life() -> None:
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="2025-2030"):
        Site(latitude_deg=51.0, date=dt.date(2040, 1, 1)).magnetic_field()


def test_fit_settings_take_gravity_from_the_site() -> None:
    assert FitSettings().accel_field == 9.81  # no site: as before
    assert FitSettings(accel_field=9.8).accel_field == 9.8
    assert FitSettings(site=Site(latitude_deg=60.0)).accel_field == pytest.approx(9.8191, abs=1e-4)
    from_file = FitSettings.model_validate({"site": {"latitude_deg": 0.0, "altitude_m": 100.0}})
    assert from_file.accel_field == pytest.approx(9.7803253359 - 3.086e-4, abs=1e-9)
    with pytest.raises(ValidationError, match="give either accel_field or the site"):
        FitSettings(site=Site(latitude_deg=60.0), accel_field=9.81)


def _record(site: Site | None) -> CalibrationRecord:
    fail = {k: FitFailure(sensor=k, model=GainModel.DIAGONAL, reason="test") for k in SensorKind}
    return CalibrationRecord(
        unit_serial="U1", station="s", line="l", run_id="r", slot=0, started_at="t0", ended_at="t1",
        routine_name="madgwick-2010", routine_hash="sha256:0", software_version="0", solver_version="0",
        accel=fail[SensorKind.ACCEL], mag=fail[SensorKind.MAG], gyro=fail[SensorKind.GYRO], verdict=Verdict.ERROR,
        site=None if site is None else site.values(),
    )


def test_a_record_names_the_site_and_its_gravity_and_without_one_is_unchanged() -> None:
    with_site = _record(Site(latitude_deg=60.0, longitude_deg=10.0, altitude_m=200.0, date=dt.date(2026, 6, 1)))
    doc = json.loads(with_site.model_dump_json())
    assert doc["site"]["gravity_mps2"] == pytest.approx(9.8191 - 200 * 3.086e-6, abs=1e-4)
    assert doc["site"]["date"] == "2026-06-01" and doc["format_version"] == 6
    assert load_record(with_site.model_dump_json()) == with_site
    plain = _record(None)
    assert "site" not in json.loads(plain.model_dump_json())
    assert load_record(plain.model_dump_json()) == plain
