"""Immutable result records: one sensor's calibration, its fit quality and the verdict.

These are what the solver produces and the results service files; they are frozen pydantic models so a
record cannot change after it is made, and every file carries a format version that loaders check.
"""

from __future__ import annotations

import json
import math
from enum import StrEnum
from typing import Any, Literal

from pydantic import SerializerFunctionWrapHandler, field_validator, model_serializer

from shared.errors import DataError
from shared.frozen import Frozen
from shared.sensor_model import GainModel, SensorKind
from shared.site import SiteValues


class Verdict(StrEnum):
    PASS = "PASS"
    FAIL = "FAIL"
    #: No numbers: the data were refused or the solver did not converge.
    ERROR = "ERROR"
    #: Fitted and every check met, but no product limits were given: not a PASS against nothing.
    UNRATED = "UNRATED"


class LimitCheck(Frozen):
    """One measured figure against its window, OpenHTF style. ``passed`` is ``None`` for a check that could
    not be made from the data (``detail`` says why); a figure that could not be measured is ``None``."""

    name: str
    value: float | None
    low: float | None = None
    high: float | None = None
    passed: bool | None
    unit: str = ""
    detail: str = ""

    @property
    def failed(self) -> bool:
        return self.passed is False


def nan_to_none(value: Any) -> Any:
    """A number that is not finite becomes ``None`` (JSON null), in nested lists too."""
    if isinstance(value, list):  # a list's numbers here, not one call each: every record's budget goes through
        return [nan_to_none(v) if isinstance(v, list) else
                None if isinstance(v, float) and not math.isfinite(v) else v for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


#: The coverage factor of the expanded uncertainty a record states, ``U = k u`` (about 95 %, as a calibration
#: certificate gives it); the product's uncertainty ceilings apply to ``U``.
COVERAGE_FACTOR = 2.0


class BudgetTerm(Frozen):
    """One source of uncertainty (the GUM's way) and its standard uncertainty in every parameter, in the
    parameter's own units and the shape of ``gain`` and ``bias``. Terms are independent of one another, so
    the combined standard uncertainty is the root sum of their squares (``FitQuality.gain_std``)."""

    #: ``noise`` (white noise of the samples), ``misfit`` (residuals beyond the noise), ``field`` (the
    #: reference field's magnitude, eq. 6's ``m``), ``angle`` (the rotation angle of eq. 7, as measured),
    #: ``period`` (eq. 7's ``T``), ``quantisation`` (the ADC step where noise does not dither it),
    #: ``drift`` (the gyro bias's departure from eq. 8's straight line).
    name: str
    detail: str = ""
    gain: list[float | None] | list[list[float | None]]
    bias: list[float | None]

    @field_validator("gain", "bias", mode="before")
    @classmethod
    def _unknown_is_none(cls, v: Any) -> Any:
        return nan_to_none(v)


class FitQuality(Frozen):
    """How good a fit is, in the sensor's output units. A standard deviation that cannot be estimated
    is ``None`` (JSON null), never a made-up number.

    ``gain_std`` and ``bias_std`` are the combined standard uncertainties ``u`` of the parameters: every
    term of ``uncertainty_budget`` together (records before format 4: the white noise alone). The expanded
    uncertainty is ``U = COVERAGE_FACTOR u``."""

    n_samples: int
    rms: float
    max_abs_residual: float
    gain_std: list[float | None] | list[list[float | None]]
    bias_std: list[float | None]
    solver_status: str
    iterations: int
    residual_unit: str
    note: str = ""
    uncertainty_budget: list[BudgetTerm] = []

    @field_validator("gain_std", "bias_std", mode="before")
    @classmethod
    def _unknown_is_none(cls, v: Any) -> Any:
        return nan_to_none(v)


class SensorCalibration(Frozen):
    """The calibration of one sensor of one unit: ``c = K u - b`` (eq. 1) and how well it fits."""

    sensor: SensorKind
    model: GainModel
    #: 3 numbers (diagonal model; ``None`` where an axis was not fitted) or a 3x3 matrix.
    gain: list[float | None] | list[list[float]]
    #: ``b`` in output units (eq. 1, 3); ``None`` where an axis was not fitted.
    bias: list[float | None]
    #: ``B`` in raw counts, with ``c = K (u - B)``.
    bias_raw: list[float]
    output_unit: str
    quality: FitQuality
    verdict: Verdict
    checks: list[LimitCheck] = []

    def gain_diagonal(self) -> list[float | None]:
        """The diagonal gains (the full model's diagonal), ``None`` for an axis not fitted."""
        if self.model is GainModel.FULL:
            return [float(row[i]) for i, row in enumerate(self.gain)]  # type: ignore[index]
        return [None if g is None else float(g) for g in self.gain]  # type: ignore[arg-type]

    def gain_std_diagonal(self) -> list[float | None]:
        sd = self.quality.gain_std
        if self.model is GainModel.FULL:
            return [row[i] for i, row in enumerate(sd)]  # type: ignore[index]
        return list(sd)  # type: ignore[arg-type]


class FitFailure(Frozen):
    """A fit that gave no numbers: the data were refused or the solver failed."""

    sensor: SensorKind
    model: GainModel
    verdict: Verdict = Verdict.ERROR
    reason: str


class VerificationPose(Frozen):
    """One verification pose as the unit read it, calibrated: what it measured and what the pose predicts."""

    pose_deg: tuple[float, float, float]  # pan, roll, tilt
    accel_mps2: list[float]  # calibrated mean over the dwell
    mag: list[float]
    gyro_dps: list[float]
    accel_magnitude_error_rel: float
    mag_magnitude_error_rel: float
    gravity_angle_deg: float  # calibrated gravity against the pose's prediction
    dip_deg: float  # angle between gravity and the Earth field
    #: The move from the pose before: the angle it turned (kinematics) and the gyro's integral over it.
    move_angle_deg: float | None = None
    move_gyro_deg: float | None = None


class Verification(Frozen):
    """The routine's verification phase for this unit: the parameters written (or applied on the line) and
    read back at poses the fit did not use (the report's Figures 5 and 6 as a gate); its checks are the
    record's ``verify_*`` checks."""

    #: ``unit``: read from the unit's own calibrated output after the write; ``raw``: the new calibration
    #: applied on the line to raw counts (the product names no writer).
    output: str
    writer: str = ""
    reason: str = ""
    poses: list[VerificationPose] = []
    #: Real seconds the station waited, gimbal still, for the fit before it verified (None: not known).
    fit_wait_s: float | None = None


FORMAT = "linecal.calibration"
#: 2 added the product, the unit-level independent checks and the UNRATED verdict; 3 the verification
#: phase (``verification``); 4 the uncertainty budget (``quality.uncertainty_budget``), with ``gain_std`` and
#: ``bias_std`` the combined uncertainty of every term; 5 the run's length on the station's clock (``cycle_s``)
#: and the verification's wait for the fit (``verification.fit_wait_s``); 6 the solver's signature
#: (``signature``: Ed25519 over the record's canonical bytes, ``shared.signing``; ``null`` when the solver had
#: no key). Versions 1 to 5 still load (as unsigned records).
FORMAT_VERSION = 6
KNOWN_VERSIONS = (1, 2, 3, 4, 5, 6)
#: The first format whose records say whether they are signed (``"signature": null`` when not).
SIGNED_FORMAT = 6


class RecordSignature(Frozen):
    """The solver's signature of a record (``shared.signing``): Ed25519 over the record's canonical bytes (its
    JSON without ``signature``, keys sorted, no spaces), by the key ``key_id`` names."""

    algorithm: Literal["ed25519"] = "ed25519"
    #: ``sha256:`` and the SHA-256 (hex) of the raw 32-byte public key: which of the line's keys signed it.
    key_id: str
    #: The 64-byte signature, base64.
    value: str

SensorResult = SensorCalibration | FitFailure


class CalibrationRecord(Frozen):
    """One unit's calibration from one run: what the results service files as ``calibration.json``."""

    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    unit_serial: str
    station: str
    line: str
    run_id: str
    slot: int
    started_at: str
    ended_at: str
    routine_name: str
    routine_hash: str
    software_version: str
    solver_version: str
    accel: SensorResult
    mag: SensorResult
    gyro: SensorResult
    verdict: Verdict
    #: The product whose limits gave the verdict (name and digest of its limits); ``None``: no product.
    product_name: str | None = None
    product_hash: str | None = None
    #: Unit-level independent checks: pose consistency with the gimbal's kinematics, the sample period
    #: against the station's clock, segment timing, stillness of every pose and still window.
    checks: list[LimitCheck] = []
    #: The site the line configured (``shared/site.py``) and the gravity its accelerometer fit used (eq. 6's
    #: ``m``); ``None``: no site, the solver's configured ``accel_field``.
    site: SiteValues | None = None
    #: The verification phase (written parameters read back at poses the fit did not use); ``None``: the
    #: routine has none.
    verification: Verification | None = None
    #: The run's length on the station's clock (s), from its first move to the end of its last segment, or of
    #: its verification; ``None`` from a station that does not say. A line's station clock is the real one,
    #: so it holds the wait for the fit; a simulated station's virtual clock stands still while it waits
    #: (``verification.fit_wait_s`` says how long it did, in real seconds).
    cycle_s: float | None = None
    #: The solver's signature (format 6); ``None``: unsigned, the solver had no signing key (written as
    #: ``"signature": null``, so an unsigned record says so).
    signature: RecordSignature | None = None

    @model_serializer(mode="wrap")
    def _without_unset_site(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # a record made without a site (or a verification) is written exactly as before the field existed
        doc: dict[str, Any] = handler(self)
        for key in ("site", "verification"):
            if doc.get(key) is None:
                doc.pop(key, None)
        if doc.get("signature") is None and self.format_version < SIGNED_FORMAT:
            doc.pop("signature", None)  # an older record is written again as it was filed
        return doc

    @staticmethod
    def overall(results: list[SensorResult], checks: list[LimitCheck] | None = None,
                rated: bool = True) -> Verdict:
        """ERROR if a sensor erred; FAIL if a sensor or a unit check failed; UNRATED without product limits."""
        verdicts = {r.verdict for r in results}
        if Verdict.ERROR in verdicts:
            return Verdict.ERROR
        if Verdict.FAIL in verdicts or any(c.failed for c in checks or []):
            return Verdict.FAIL
        return Verdict.PASS if rated else Verdict.UNRATED

    def failed_checks(self) -> list[str]:
        """Names of every failed check as ``sensor.check`` or ``unit.check``."""
        out = [f"unit.{c.name}" for c in self.checks if c.failed]
        for r in (self.accel, self.mag, self.gyro):
            if isinstance(r, SensorCalibration):
                out.extend(f"{r.sensor.value}.{c.name}" for c in r.checks if c.failed)
        return out


def load_record(text: str | bytes) -> CalibrationRecord:
    """Parse a ``calibration.json``; refuses a file of another format or an unknown version."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"calibration record is not JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise DataError(f"not a linecal calibration record (format {found!r}, expected {FORMAT!r})")
    if doc.get("format_version") not in KNOWN_VERSIONS:
        raise DataError(
            f"calibration record format version {doc.get('format_version')!r} is not known to this linecal "
            f"(it reads versions {', '.join(map(str, KNOWN_VERSIONS))}); upgrade linecal to read it."
        )
    return CalibrationRecord.model_validate(doc)
