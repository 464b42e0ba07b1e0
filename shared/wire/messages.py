"""JSON messages of the line: run and segment events, gimbal state (pydantic, frozen, versioned by key).

A run is the calibration routine executed once on a gimbal for the units in its slots. Events are the
only thing that tells the solver which samples belong to which pose: a ``Segment`` is published when a
segment ends and names, per slot, the device sample range ``[first_seq, end_seq)`` it covers.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter

from shared.frozen import Frozen

ENCODING_JSON = "application/json"




class Pose(Frozen):
    pan_deg: float = 0.0
    roll_deg: float = 0.0
    tilt_deg: float = 0.0


class SlotInfo(Frozen):
    slot: int = Field(ge=0)
    unit_serial: str
    rate_hz: float = Field(gt=0)
    #: ADC rails (low, high) in raw counts per sensor; a value at a rail is saturated.
    accel_range: tuple[int, int] | None = None
    gyro_range: tuple[int, int] | None = None
    mag_range: tuple[int, int] | None = None
    #: Whether the device numbers its samples (a counter column or field): without one, samples lost whole
    #: cannot be seen. ``None``: the station did not say.
    counter: bool | None = None


class SegmentKind(StrEnum):
    STATIC = "static"
    STILL_BEFORE = "still_before"
    ROTATION = "rotation"
    STILL_AFTER = "still_after"


class SlotRange(Frozen):
    slot: int
    first_seq: int
    end_seq: int


class RunStarted(Frozen):
    type: Literal["run_started"] = "run_started"
    station: str
    line: str
    run_id: str
    started_at: str
    routine_name: str
    routine_hash: str
    routine: dict[str, Any]
    software_version: str
    slots: list[SlotInfo]
    #: Number of segments the routine will publish; the run is complete only with all of them.
    segments_expected: int
    #: The units' mounting on the gimbal as configured (fixed-axis angles x, y, z, deg), for the pose checks.
    mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: The product the batch runs against (a product file's content, see ``shared/product.py``), or None to
    #: use the solver's default product.
    product: dict[str, Any] | None = None
    #: Station clock (s) as the run starts, before its first move (a simulated station's virtual clock);
    #: ``None`` from a station that does not send it.
    t_s: float | None = None


class Segment(Frozen):
    type: Literal["segment"] = "segment"
    run_id: str
    index: int = Field(ge=0)
    step: int = Field(ge=0)
    kind: SegmentKind
    pose: Pose
    #: For the three segments of a gyro step: the sensor axis rotated about and the signed angle.
    rotation_axis: Literal["x", "y", "z"] | None = None
    rotation_angle_deg: float | None = None
    ranges: list[SlotRange]
    #: Station clock (s) at the segment's first and end marks, for the timing checks (sample rate against
    #: the station's clock); ``None`` from a station that does not send them.
    t_first_s: float | None = None
    t_end_s: float | None = None
    #: How long the station expected the segment to last (s): the dwell or still time, or the servo move
    #: time predicted from the axis speed; ``None`` if not predicted.
    expected_s: float | None = None


class RunCompleted(Frozen):
    type: Literal["run_completed"] = "run_completed"
    run_id: str
    ended_at: str
    segments: int
    #: Sample blocks published per slot (slot -> count), so a receiver knows it has them all.
    blocks: dict[int, int]
    #: Station clock (s) at the end of the run's last segment.
    t_s: float | None = None


class RunAborted(Frozen):
    type: Literal["run_aborted"] = "run_aborted"
    run_id: str
    ended_at: str
    reason: str


class VerifyMean(Frozen):
    """One slot's output over a span of samples, per channel (``ax ay az gx gy gz mx my mz``): the count,
    mean and standard deviation, in the units of the slot's ``output`` (see ``SlotVerification``)."""

    count: int = Field(ge=0)
    mean: list[float] = Field(min_length=9, max_length=9)
    sd: list[float] = Field(min_length=9, max_length=9)


class VerifyPose(Frozen):
    """A verification pose: the pose reached, the still dwell there and, from the second pose on, the move
    that led there from the pose before (its samples from the end of that dwell to the start of this one:
    the gyro's integral over them is the rotation of the move)."""

    pose: Pose
    dwell: VerifyMean
    move: VerifyMean | None = None
    #: Station clock (s) at the dwell's first and end marks.
    t_first_s: float
    t_end_s: float


class SlotVerification(Frozen):
    """What one slot's unit read at the verification poses after its calibration was written."""

    slot: int = Field(ge=0)
    unit_serial: str
    #: ``unit``: the unit's own calibrated output, counts of the product writer's ``output_lsb``; ``raw``:
    #: raw counts, to which the solver applies the new calibration (no writer: verified on the line).
    output: Literal["unit", "raw"]
    #: What stored the parameters in the unit ("" for ``raw``).
    writer: str = ""
    #: Why the slot was not (or not completely) verified: the write failed, the phase was cut short, no fit
    #: came. Empty when every pose was measured.
    reason: str = ""
    #: Not verified because the solver gave no parameters for the unit (its fit failed: it fails already).
    skipped: bool = False
    poses: list[VerifyPose] = []


class RunVerified(Frozen):
    """The end of a run with a verification phase (the routine's ``[verify]``): published after
    ``RunCompleted`` once the solver's fit was written to the units and read back at poses the fit did not
    use. The solver files the run's records only with it."""

    type: Literal["run_verified"] = "run_verified"
    run_id: str
    ended_at: str
    slots: list[SlotVerification]
    #: Why the phase did not complete for every slot (an abort, a device that failed, no fit in time).
    reason: str = ""
    #: Station clock (s) at the end of the phase (its last pose's dwell).
    t_s: float | None = None
    #: Real seconds the station waited, gimbal still, for the solver's fit before the phase (on a simulated
    #: station's virtual clock this wait takes no time, so ``t_s`` leaves it out).
    fit_wait_s: float | None = None


Event = Annotated[RunStarted | Segment | RunCompleted | RunAborted | RunVerified, Field(discriminator="type")]
EVENT = TypeAdapter(Event)


class StationCounts(Frozen):
    """What a station has counted since it started, carried in its state for the plant's monitoring (the
    console exposes them as per-station metrics, so no station PC needs a port of its own)."""

    #: Devices (an IMU port, the Maestro) opened again after they failed, and attempts that did not work.
    reopens: int = Field(default=0, ge=0)
    reopens_failed: int = Field(default=0, ge=0)
    #: The runs held in the station's retention until their final report, their bytes, and the runs its
    #: bounds dropped before a final report came (their units must be run again if nobody filed them).
    retention_runs: int = Field(default=0, ge=0)
    retention_bytes: int = Field(default=0, ge=0)
    retention_dropped: int = Field(default=0, ge=0)


class GimbalState(Frozen):
    station: str
    run_id: str | None
    target: Pose
    reported: Pose
    moving: bool
    step: int
    steps: int
    progress: float = Field(ge=0.0, le=1.0)
    phase: str
    t_s: float
    #: "ok", or "degraded" while a device of the station (an IMU port, the Maestro) is down and being
    #: reopened; ``degraded_reason`` then says which and why.
    health: Literal["ok", "degraded"] = "ok"
    degraded_reason: str = ""
    #: The station's counters; ``None`` from a station that does not send them.
    counts: StationCounts | None = None
