"""Where a line stands: the local gravity for eq. 6's accelerometer ``m`` and the Earth field's direction.

Gravity is WGS84's normal gravity on the ellipsoid (Somigliana's closed formula) with the free-air
correction for the height above it, ``-3.086e-6 s^-2 * h``: good to a few 1e-4 m/s^2, the size of local
anomalies, which only a gravity survey of the site would give. The magnetic field's inclination and
declination come from the World Magnetic Model (``pygeomag``, installed with the server profile); the
prediction of a routine's accuracy uses them to say which axes a routine leaves poorly excited.

Without a site nothing changes: the solver keeps its configured ``accel_field`` and the prediction the
simulator's 70 deg inclination.
"""

from __future__ import annotations

import datetime as dt
import math

from pydantic import Field

from shared.errors import ConfigError
from shared.frozen import Frozen

#: WGS84 normal gravity at the equator (m/s^2), Somigliana's constant k and the first eccentricity squared.
_GAMMA_E_MPS2 = 9.7803253359
_SOMIGLIANA_K = 0.00193185265241
_E2 = 0.00669437999013
#: Free-air gradient of gravity, s^-2 (m/s^2 per metre of height).
FREE_AIR_PER_S2 = 3.086e-6
#: Standard uncertainty of that model at a site without a survey (m/s^2): the size of local anomalies.
NORMAL_GRAVITY_SD_MPS2 = 3e-4


def normal_gravity_mps2(latitude_deg: float, altitude_m: float = 0.0) -> float:
    """WGS84 normal gravity at ``latitude_deg`` on the ellipsoid, less the free-air gradient times the height."""
    s2 = math.sin(math.radians(latitude_deg)) ** 2
    on_ellipsoid = _GAMMA_E_MPS2 * (1 + _SOMIGLIANA_K * s2) / math.sqrt(1 - _E2 * s2)
    return on_ellipsoid - FREE_AIR_PER_S2 * altitude_m


class MagneticField(Frozen):
    """The Earth field at a site: inclination (below the horizontal, positive down), declination (east of
    true north) and total intensity (nT), and the model they came from."""

    inclination_deg: float
    declination_deg: float
    intensity_nt: float
    model: str


class Site(Frozen):
    """A line's place on Earth. ``date`` is when the magnetic field is evaluated (the WMM drifts by about a
    tenth of a degree a year); without it the model's epoch is used, so a result never depends on the day
    a command runs. ``heading_deg`` is the true heading of the gimbal's x axis at pan 0, if known; without
    it the prediction takes that axis to point to magnetic north (as the simulator does)."""

    latitude_deg: float = Field(ge=-90, le=90)
    #: East positive; only the magnetic field depends on it.
    longitude_deg: float = Field(default=0.0, ge=-180, le=180)
    #: Height above the WGS84 ellipsoid (m).
    altitude_m: float = Field(default=0.0, ge=-500, le=10000)
    date: dt.date | None = None
    heading_deg: float | None = None

    def gravity_mps2(self) -> float:
        """The accelerometer's ``m`` of eq. 6 here (WGS84 normal gravity, free-air corrected)."""
        return normal_gravity_mps2(self.latitude_deg, self.altitude_m)

    def magnetic_field(self) -> MagneticField:
        """Inclination, declination and intensity from the World Magnetic Model at this site and date."""
        try:
            from pygeomag import GeoMag
        except ImportError as exc:
            raise ConfigError("the site's magnetic field needs the World Magnetic Model package pygeomag; "
                              "install linecal[server] (or pip install pygeomag)") from exc
        geomag = GeoMag()
        year = geomag.life_span[0] if self.date is None else _decimal_year(self.date)
        try:
            r = geomag.calculate(glat=self.latitude_deg, glon=self.longitude_deg, alt=self.altitude_m / 1000.0,
                                 time=year)
        except Exception as exc:  # pygeomag raises bare exceptions for a date outside the model's life
            lo, hi = geomag.life_span
            raise ConfigError(f"the World Magnetic Model could not give the field at {self}: {exc}; expected a "
                              f"date within the model's life ({lo:g}-{hi:g}): give the site's date in it") from exc
        return MagneticField(inclination_deg=float(r.i), declination_deg=float(r.d), intensity_nt=float(r.f),
                             model=str(geomag.model))

    def values(self) -> SiteValues:
        """What a record states about the site: the place and the gravity used."""
        return SiteValues(latitude_deg=self.latitude_deg, longitude_deg=self.longitude_deg,
                          altitude_m=self.altitude_m, date=self.date, gravity_mps2=round(self.gravity_mps2(), 6))


class SiteValues(Frozen):
    """The site a calibration was made at and the gravity its accelerometer fit used (``m`` of eq. 6)."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    date: dt.date | None = None
    gravity_mps2: float


def _decimal_year(day: dt.date) -> float:
    start = dt.date(day.year, 1, 1)
    length = (dt.date(day.year + 1, 1, 1) - start).days
    return day.year + (day - start).days / length
