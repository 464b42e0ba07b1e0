"""A fitted unit's calibration record, the line of the run report that tells its station about it, the
parameters the station writes into the unit for its verification, and the request that files the record."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from services.solver.assembler import RunReady
from services.solver.fitting import UnitFit
from shared.calibration import gain_and_bias
from shared.errors import DataError
from shared.product import Product
from shared.records import CalibrationRecord, FitFailure, SensorCalibration, Verdict
from shared.site import SiteValues
from shared.unit_dataset import UnitDataset
from shared.version import __version__
from shared.wire.results import SensorParameters, StoreRequest, UnitParameters, UnitReport


def parameters_to_write(record: CalibrationRecord) -> UnitParameters | None:
    """What the station writes into the unit: only for a unit that passed (or is unrated) with all three
    sensors calibrated on every axis."""
    if record.verdict not in (Verdict.PASS, Verdict.UNRATED):
        return None
    sensors: dict[str, SensorParameters] = {}
    for name in ("accel", "mag", "gyro"):
        cal = getattr(record, name)
        if not isinstance(cal, SensorCalibration):
            return None
        try:
            K, b = gain_and_bias(cal)
        except DataError:
            return None
        sensors[name] = SensorParameters(gain=K.tolist(), bias=b.tolist(), output_unit=cal.output_unit)
    return UnitParameters(**sensors)


def _diag(cal: SensorCalibration | FitFailure) -> list[float | None] | None:
    if not isinstance(cal, SensorCalibration):
        return None
    if cal.model.value == "diagonal":
        return list(cal.gain)  # type: ignore[arg-type]
    return [row[i] for i, row in enumerate(cal.gain)]  # type: ignore[index]


def make_record(run: RunReady, fit: UnitFit, product: Product | None, site: SiteValues | None) -> CalibrationRecord:
    """The unit's record of the run: its fits, checks and verdict against the product (unrated without one)."""
    s = run.started
    results = [fit.accel, fit.mag, fit.gyro]
    return CalibrationRecord(
        unit_serial=fit.dataset.unit_serial, station=s.station, line=s.line, run_id=s.run_id,
        slot=fit.dataset.slot, started_at=s.started_at, ended_at=run.completed.ended_at,
        routine_name=s.routine_name, routine_hash=s.routine_hash, software_version=s.software_version,
        solver_version=__version__, accel=fit.accel, mag=fit.mag, gyro=fit.gyro,
        product_name=product.name if product else None, product_hash=product.digest() if product else None,
        checks=fit.checks, verdict=CalibrationRecord.overall(results, fit.checks, rated=product is not None),
        site=site, cycle_s=station_seconds(s.t_s, run.completed.t_s),
    )


def station_seconds(start: float | None, end: float | None) -> float | None:
    """From one station clock reading to another (None if either is unknown)."""
    return None if start is None or end is None else end - start


def unit_report(record: CalibrationRecord, fit: UnitFit) -> UnitReport:
    """The unit's line of the run report: verdict, gains, residuals, why a sensor failed."""
    return UnitReport(
        unit_serial=record.unit_serial, slot=record.slot, verdict=record.verdict,
        accel_gain=_diag(fit.accel), gyro_gain=_diag(fit.gyro), mag_gain=_diag(fit.mag),
        accel_rms=fit.accel.quality.rms if isinstance(fit.accel, SensorCalibration) else None,
        mag_rms=fit.mag.quality.rms if isinstance(fit.mag, SensorCalibration) else None,
        reasons=[f"{r.sensor.value}: {r.reason}" for r in (fit.accel, fit.mag, fit.gyro)
                 if isinstance(r, FitFailure)],
        failed_checks=record.failed_checks(),
    )


def store_requests(records: Sequence[CalibrationRecord], datasets: Iterable[UnitDataset]) -> list[StoreRequest]:
    """Each record with its unit's dataset files, as the results service files them (making the files is the
    slow part of a hand-over: call this once the run's station has heard its fit)."""
    by_serial = {d.unit_serial: d for d in datasets}
    return [StoreRequest(record=rec, files=by_serial[rec.unit_serial].files()) for rec in records]
