"""Named faults of the simulated station, for tests and demonstrations (the ``faults`` list of
``[simulator]``). Each is a physical misbehaviour of the hardware, never a branch in the agent:

- ``servo-short``: an obstruction stops the servo ``short_deg`` before its target on every move of
  ``gimbal_axis`` spanning at least ``min_span_deg`` (by default the roll axis: its 180 deg x and z
  rotations turn 150 deg), while the Maestro's pulse reaches the target and reports it;
- ``moved-pose``: a loose axis at one pose of the grid: every time the gimbal is sent to ``pose`` (or
  the first ``visits`` times), the platform swings by ``amplitude_deg`` about ``gimbal_axis`` and back,
  ``after_s`` after the pulses arrive (inside the dwell that follows the settle time) for ``duration_s``;
- ``rate-error``: the unit in ``slot`` samples ``fraction`` faster than its nominal rate (2 %), which it
  still reports;
- ``mounted-rotated``: the unit in ``slot`` sits rotated by ``rotation_deg`` (fixed-axis x, y, z; 90 deg
  about z by default) in its slot, while the station configuration says it is mounted as usual;
- ``lag``: the agent stalls: simulated time jumps by ``lag_s`` inside the agent's next sleep after a
  move of ``gimbal_axis`` spanning at least ``min_span_deg`` starts (by default a roll move: the x and z
  rotations'), as when a real agent's thread is starved while the hardware goes on. Needs the in-process
  virtual clock;
- ``cal-write-corrupt``: the unit in ``slot`` acknowledges a calibration write (``$CAL,W``) but its register
  stores one value wrong: the float32 image of value ``index`` (0-35 in the write's order; 0: the
  accelerometer's K[0][0]) with bit ``bit`` flipped (22, the mantissa's top bit: the simulated units' accelerometer
  x gain becomes 1.41x), a flash write error the unit does not notice. Only the verification poses can find it;
- ``servo-wear``: the servo of ``gimbal_axis`` wears run by run (its feedback potentiometer's track, its
  gears): from run ``start_run`` on, every run its joint turns ``turn_error_per_run_deg`` more per 180 deg
  commanded than in the run before (the pose angles away from the axis's zero by the same share), while the
  Maestro reports its pulses at their targets. A fault over many runs, not one of the demo's ``--fault``:
  one run cannot show it (``FAULT_NAMES`` are those); a station's ``[simulator]`` names it in ``faults``.
  The run number is the station's batch count since it started (a restarted station starts unworn).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from shared.frozen import Frozen
from shared.wire.messages import Pose

GimbalAxis = Literal["pan", "roll", "tilt"]


class ServoShort(Frozen):
    name: Literal["servo-short"] = "servo-short"
    #: The roll axis: the shipped routines' x and z rotations turn it (their pan is a pose, never a rotation).
    gimbal_axis: GimbalAxis = "roll"
    short_deg: float = Field(default=30.0, gt=0)
    min_span_deg: float = Field(default=120.0, gt=0)


class MovedPose(Frozen):
    name: Literal["moved-pose"] = "moved-pose"
    pose: Pose = Pose(roll_deg=45.0, tilt_deg=45.0)
    gimbal_axis: GimbalAxis = "roll"
    amplitude_deg: float = Field(default=3.0, gt=0)
    after_s: float = Field(default=0.6, ge=0)
    duration_s: float = Field(default=0.4, gt=0)
    #: How many visits of the pose swing (0: every one).
    visits: int = Field(default=0, ge=0)


class RateError(Frozen):
    name: Literal["rate-error"] = "rate-error"
    slot: int = Field(default=0, ge=0)
    fraction: float = Field(default=0.02, gt=-0.5, lt=0.5)


class MountedRotated(Frozen):
    name: Literal["mounted-rotated"] = "mounted-rotated"
    slot: int = Field(default=0, ge=0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 90.0)


class Lag(Frozen):
    name: Literal["lag"] = "lag"
    lag_s: float = Field(default=5.0, gt=0)
    gimbal_axis: GimbalAxis = "roll"
    min_span_deg: float = Field(default=120.0, gt=0)


class CalWriteCorrupt(Frozen):
    name: Literal["cal-write-corrupt"] = "cal-write-corrupt"
    slot: int = Field(default=0, ge=0)
    #: Which of the write's 36 values (per sensor accel, mag, gyro: K row-major 9, then b 3).
    index: int = Field(default=0, ge=0, le=35)
    #: Which bit of its float32 image (0: the mantissa's lowest, 22: its highest, 23-30: exponent, 31: sign).
    bit: int = Field(default=22, ge=0, le=31)


class ServoWear(Frozen):
    name: Literal["servo-wear"] = "servo-wear"
    #: The roll axis: the shipped routines' x and z rotations turn it.
    gimbal_axis: GimbalAxis = "roll"
    #: How much more a 180 deg turn of the axis turns each run (negative: less); a rig check's limit is 1 deg.
    turn_error_per_run_deg: float = Field(default=0.05, ge=-5.0, le=5.0)
    #: The last run before the wear: its error is zero there and grows by the amount above every run after.
    start_run: int = Field(default=0, ge=0)

    def turn_error_rel(self, run: int) -> float:
        """The joint's extra turn in run ``run``, relative to the commanded angle from the axis's zero."""
        return self.turn_error_per_run_deg / 180.0 * max(0, run - self.start_run)


AnyFault = ServoShort | MovedPose | RateError | MountedRotated | Lag | CalWriteCorrupt | ServoWear
Fault = Annotated[AnyFault, Field(discriminator="name")]

_BY_NAME: dict[str, type[AnyFault]] = {
    "servo-short": ServoShort, "moved-pose": MovedPose, "rate-error": RateError,
    "mounted-rotated": MountedRotated, "lag": Lag, "cal-write-corrupt": CalWriteCorrupt,
}
#: The faults one run shows, by name (``linecal demo --fault``); ``servo-wear`` needs many runs and is not one.
FAULT_NAMES: tuple[str, ...] = tuple(_BY_NAME)
_OF_ONE_UNIT = (RateError, MountedRotated, CalWriteCorrupt)


def fault_named(name: str, slot: int = 0) -> AnyFault:
    """The named fault with its defaults; ``slot`` for the faults of one unit."""
    try:
        cls = _BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown fault {name!r}; the simulator knows {', '.join(FAULT_NAMES)}") from None
    if cls in _OF_ONE_UNIT:
        return cls(slot=slot)
    return cls()


def fault_slot(fault: AnyFault) -> int | None:
    """The slot a fault of one unit affects; None for a fault of the gimbal (every unit on it)."""
    return fault.slot if isinstance(fault, _OF_ONE_UNIT) else None
