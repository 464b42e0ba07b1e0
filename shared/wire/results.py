"""Messages between the solver and the results service, and the solver's run reports."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from shared.records import CalibrationRecord, Verdict


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class StoreRequest(_Frozen):
    """One unit's record and the report's dataset files (name -> CSV text)."""

    record: CalibrationRecord
    files: dict[str, str]


class StoreAck(_Frozen):
    unit_serial: str
    run_id: str
    #: ``stored``: written now; ``duplicate``: this run was stored before (not written twice);
    #: ``rejected``: the request is invalid and retrying will not help (see ``reason``).
    status: Literal["stored", "duplicate", "rejected"]
    path: str = ""
    reason: str = ""


class UnitReport(_Frozen):
    unit_serial: str
    slot: int
    verdict: Verdict
    accel_gain: list[float | None] | None = None
    gyro_gain: list[float | None] | None = None
    mag_gain: list[float | None] | None = None
    accel_rms: float | None = None
    mag_rms: float | None = None
    reasons: list[str] = []
    #: Names of the checks that failed, as ``sensor.check`` (e.g. ``gyro.rotation_angle_x``).
    failed_checks: list[str] = []


class RunReport(_Frozen):
    """Published by the solver for every run it saw finish: fitted, or failed with the reason."""

    station: str
    run_id: str
    status: Literal["fitted", "failed"]
    reason: str = ""
    units: list[UnitReport] = []
    serials: list[str] = []
