"""Fit many units' datasets in one go: every accelerometer, magnetometer and gyroscope of a batch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pydantic import Field, model_validator

from services.calibration.evidence import rotation_checks, unit_checks
from services.calibration.field import FieldFitter, FieldJob
from services.calibration.gyro import GyroFitter, GyroJob
from services.calibration.rotations import RigAccuracy, bias_track, eq7_rotations
from services.calibration.turn import FieldCalibration, MeasuredTurn
from shared.calibration import gain_and_bias
from shared.frozen import Frozen
from shared.limits import Limits, rate
from shared.records import FitFailure, LimitCheck, SensorCalibration, SensorResult
from shared.sensor_model import GainModel, SensorKind
from shared.site import NORMAL_GRAVITY_SD_MPS2, Site
from shared.unit_dataset import UnitDataset


class FitSettings(Frozen):
    """How the line calibrates: field magnitudes (eq. 5), gain models and PASS/FAIL limits.

    With a ``site`` the accelerometer's ``m`` is the site's normal gravity (``shared/site.py``) and every
    record names the site and that value; without one ``accel_field`` is used as given."""

    #: Local gravity in m/s^2 (the report uses 9.8; set your site's value, or give the site).
    accel_field: float = Field(default=9.81, gt=0)
    #: Standard uncertainty of that gravity (m/s^2); None: the site model's (NORMAL_GRAVITY_SD_MPS2) with a
    #: site, else exact (a surveyed value: give its uncertainty).
    accel_field_sd_mps2: float | None = Field(default=None, ge=0)
    site: Site | None = None
    mag_field: float = Field(default=1.0, gt=0)
    #: Standard uncertainty of ``mag_field``; 0: the magnetometer is calibrated to the local field's
    #: magnitude, 1 by definition.
    mag_field_sd: float = Field(default=0.0, ge=0)
    #: The symmetric 3x3 gain (cross-axis, soft iron) by default; a product may choose the report's diagonal.
    accel_model: GainModel = GainModel.FULL
    mag_model: GainModel = GainModel.FULL
    #: The gyro's model; None: the 3x3 gain from the three rotations about their measured axes (cross-axis
    #: and alignment) where the routine turns all three axes, else the diagonal one of the axes it turns.
    gyro_model: GainModel | None = None
    #: The rig's accuracy where a unit cannot measure a rotation's angle or axis itself (deg, 1 sd).
    rig_angle_sd_deg: float = Field(default=0.3, ge=0)
    rig_axis_sd_deg: float = Field(default=0.3, ge=0)

    @model_validator(mode="before")
    @classmethod
    def _gravity_of_the_site(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("site") is None:
            return data
        site = data["site"] if isinstance(data["site"], Site) else Site.model_validate(data["site"])
        g = site.gravity_mps2()
        if "accel_field" in data and abs(float(data["accel_field"]) - g) > 1e-6:
            raise ValueError(f"accel_field {data['accel_field']} m/s^2 and the site's gravity {g:.6f} m/s^2 "
                             "disagree; give either accel_field or the site, not both")
        return {**data, "site": site, "accel_field": g}

    def gravity_sd(self) -> tuple[float, str]:
        """The accelerometer's ``m`` uncertainty and where it comes from."""
        if self.accel_field_sd_mps2 is not None:
            return self.accel_field_sd_mps2, "the configured gravity's stated uncertainty"
        if self.site is not None:
            return NORMAL_GRAVITY_SD_MPS2, "WGS84 normal gravity at the site, against local anomalies"
        return 0.0, "the configured gravity, taken as exact (give accel_field_sd_mps2, or the site)"


@dataclass(frozen=True)
class UnitFit:
    dataset: UnitDataset
    accel: SensorResult
    mag: SensorResult
    gyro: SensorResult
    #: Unit-level independent checks (pose consistency, timing, stillness).
    checks: list[LimitCheck]


class BatchFitter:
    def __init__(self, settings: FitSettings) -> None:
        self.settings = settings
        self.field = FieldFitter()
        self.gyro = GyroFitter()

    def warm(self, n_poses: int, batch: int) -> None:
        """Build the solvers for a routine's shape (its static pose count) and batches of up to ``batch``
        units before the first such run arrives; the diagonal gyro's eq. 7 solver too."""
        for model in {self.settings.accel_model, self.settings.mag_model}:
            self.field.solver(model, n_poses).warm(batch)
        if self.settings.gyro_model is not GainModel.FULL:
            self.gyro.axis_solver.warm(batch)

    def _field_jobs(self, d: UnitDataset, limits: Limits) -> list[tuple[SensorKind, FieldJob | FitFailure]]:
        s = self.settings
        g_sd, g_source = s.gravity_sd()
        out: list[tuple[SensorKind, FieldJob | FitFailure]] = []
        for kind, raw, sd, m, m_sd, source, model in (
                (SensorKind.ACCEL, d.accel, d.accel_pose_sd, s.accel_field, g_sd, g_source,
                 limits.accel.model or s.accel_model),
                (SensorKind.MAG, d.mag, d.mag_pose_sd, s.mag_field, s.mag_field_sd,
                 "the local field's magnitude, 1 by definition" if s.mag_field_sd == 0 else "the configured field",
                 limits.mag.model or s.mag_model)):
            if kind in d.problems:
                out.append((kind, FitFailure(sensor=kind, model=model, reason=d.problems[kind])))
                continue
            out.append((kind, FieldJob(kind, raw, field=m, model=model, raw_range=d.ranges[kind],
                                       pose_sd=sd if d.pose_counts is not None else None,
                                       pose_n=d.pose_counts if sd is not None else None,
                                       field_sd=m_sd, field_source=source)))
        return out

    def fit(self, datasets: list[UnitDataset], limits: list[Limits] | None = None) -> list[UnitFit]:
        """Fit every unit; ``limits[i]`` rates unit ``i`` (its product), the sanity defaults without.

        The accelerometers and magnetometers first: their calibrations measure the angle each gyro rotation
        really turned (``rotations.py``), which eq. 7 then uses."""
        s = self.settings
        rating = limits or [Limits()] * len(datasets)
        results: dict[SensorKind, list[SensorResult | None]] = {k: [None] * len(datasets) for k in SensorKind}
        covs: dict[SensorKind, list[FieldCalibration | None]] = {k: [None] * len(datasets) for k in SensorKind}
        field_jobs: list[tuple[int, FieldJob]] = []
        for i, d in enumerate(datasets):
            for kind, job in self._field_jobs(d, rating[i]):
                if isinstance(job, FitFailure):
                    results[kind][i] = job
                else:
                    field_jobs.append((i, job))
        for (i, job), got in zip(field_jobs, self.field.fit_outcomes([j for _, j in field_jobs]), strict=True):
            results[job.sensor][i] = got.result
            if isinstance(got.result, SensorCalibration) and got.direction_cov is not None:
                K, b = gain_and_bias(got.result)
                covs[job.sensor][i] = FieldCalibration(K, b, got.result.model, got.direction_cov)
        rig = RigAccuracy(s.rig_angle_sd_deg, s.rig_axis_sd_deg)
        gyro_jobs: list[tuple[int, GyroJob]] = []
        turns: list[dict[int, MeasuredTurn | str]] = [{} for _ in datasets]
        for i, d in enumerate(datasets):
            model = rating[i].gyro.model or s.gyro_model or (
                GainModel.FULL if sorted(d.gyro) == [0, 1, 2] else GainModel.DIAGONAL)
            if SensorKind.GYRO in d.problems:
                results[SensorKind.GYRO][i] = FitFailure(sensor=SensorKind.GYRO, model=model,
                                                         reason=d.problems[SensorKind.GYRO])
                continue
            rotations, turns[i] = eq7_rotations(d.gyro, covs[SensorKind.ACCEL][i], covs[SensorKind.MAG][i], rig)
            period = d.timing.period_s if d.timing is not None else 1.0 / d.rate_hz
            gyro_jobs.append((i, GyroJob(rotations, model=model, bias_track=bias_track(d.stillness, period))))
        for (i, _), res in zip(gyro_jobs, self.gyro.fit([j for _, j in gyro_jobs]), strict=True):
            results[SensorKind.GYRO][i] = res
        out = []
        for i, d in enumerate(datasets):
            acc, mag, gyr = (results[k][i] for k in (SensorKind.ACCEL, SensorKind.MAG, SensorKind.GYRO))
            assert acc is not None and mag is not None and gyr is not None
            lim = rating[i]
            if isinstance(acc, SensorCalibration):
                acc = rate(acc, lim.accel)
            if isinstance(mag, SensorCalibration):
                mag = rate(mag, lim.mag)
            if isinstance(gyr, SensorCalibration):
                commanded = {a: g.angle_deg for a, g in d.gyro.items()}
                gyr = rate(gyr, lim.gyro, rotation_checks(turns[i], commanded, lim.checks))
            out.append(UnitFit(d, acc, mag, gyr, unit_checks(d, acc, gyr, lim.checks)))
        return out
