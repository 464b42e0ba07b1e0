"""The calibration routine (the report's command script, section 6) as a declarative TOML file.

Three kinds of step:

- ``grid``: static poses whose samples are averaged (``dwell_s`` each, after the gimbal settles); the
  loops nest pan, roll, tilt as in the report.
- ``poses``: an explicit list of static poses, ``poses_deg = [[pan, roll, tilt], ...]`` in degrees,
  measured in the order given (order them for servo travel: ``order_for_travel``), ``dwell_s`` each.
- ``rotation``: a gyro rotation of one gimbal axis from ``start_deg`` to ``end_deg`` with a stationary
  mean of ``still_s`` before and after. ``speed`` (Maestro units, 0.25 us per 10 ms) sets the axis speed
  for the rotation alone (the servo's top speed, say); without it the axis keeps its configured speed.
  ``still_as_static = true`` makes the solver use the two still windows as static poses of the
  accelerometer and magnetometer fits (eq. 6) as well: their poses are known from the step.

An optional ``[settle]`` table replaces the fixed settle time after each move by settle detection: a
pose's dwell (or a still window) starts as soon as the raw gyro of every slot is still, its standard
deviation over ``window_s`` at most ``gyro_sd_max_dps`` on every axis (raw counts converted with the
product's nominal gyro gain, or ``gyro_dps_per_count``), and at the latest after the gimbal's
``settle_s`` (the fixed settle of a routine without ``[settle]``) or ``ceiling_s`` when given.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from shared.errors import ConfigError, LinecalError
from shared.fileconfig import describe_validation_error
from shared.frozen import Frozen
from shared.kinematics import mounting_matrix, pose_angle_deg, rot_x, rot_z, sensor_to_world
from shared.sensor_model import FloatArray
from shared.wire.messages import Pose
from stations.gimbal import AXIS_NAMES, AngleOutOfRangeError, GimbalConfig
from stations.gimbal_travel import ServoTiming, detected_settle_s, pulse_ramp_s


class Span(Frozen):
    """``start:step:stop`` inclusive, as in the report's ``-180 : 45 : 180``."""

    start: float
    stop: float
    step: float = Field(gt=0)

    def values(self) -> list[float]:
        n = int(np.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return [float(self.start + i * self.step) for i in range(max(n, 0))]


Angles = list[float] | Span


class GridStep(Frozen):
    kind: Literal["grid"] = "grid"
    pan_deg: Angles = [0.0]
    roll_deg: Angles = Span(start=-180, stop=180, step=45)
    tilt_deg: Angles = Span(start=-90, stop=90, step=45)
    dwell_s: float = Field(default=1.0, gt=0)

    def poses(self) -> list[Pose]:
        def vals(a: Angles) -> list[float]:
            return a.values() if isinstance(a, Span) else list(a)

        return [Pose(pan_deg=p, roll_deg=r, tilt_deg=t)
                for p in vals(self.pan_deg) for r in vals(self.roll_deg) for t in vals(self.tilt_deg)]


class PosesStep(Frozen):
    """Static poses in the order given, ``[pan, roll, tilt]`` in degrees each."""

    kind: Literal["poses"] = "poses"
    poses_deg: list[list[float]] = Field(min_length=1)
    dwell_s: float = Field(default=1.0, gt=0)

    @field_validator("poses_deg")
    @classmethod
    def _triples(cls, v: list[list[float]]) -> list[list[float]]:
        for i, p in enumerate(v):
            if len(p) != 3:
                raise ValueError(f"pose {i} is {p}: every pose is [pan, roll, tilt] in degrees, three numbers")
            if not all(np.isfinite(p)):
                raise ValueError(f"pose {i} is {p}: every angle must be a finite number of degrees")
        for i in range(1, len(v)):
            if v[i] == v[i - 1]:
                raise ValueError(f"poses {i - 1} and {i} are the same pose {v[i]}: measure it once with a longer "
                                 "dwell_s, or move elsewhere in between")
        return v

    def poses(self) -> list[Pose]:
        return [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in self.poses_deg]


class RotationStep(Frozen):
    kind: Literal["rotation"] = "rotation"
    #: The sensor axis this rotation turns about (with the default mounting: roll x, tilt y, pan z).
    axis: Literal["x", "y", "z"]
    gimbal_axis: Literal["pan", "roll", "tilt"]
    start_deg: float
    end_deg: float
    still_s: float = Field(default=2.0, gt=0)
    #: The other axes' angles during the rotation.
    pose: Pose = Pose()
    #: Maestro speed of the rotating axis during the rotation (0.25 us per 10 ms); None: its configured speed.
    speed: int | None = Field(default=None, ge=1, le=16383)
    #: The still windows before and after are static poses of the accelerometer and magnetometer fits too.
    still_as_static: bool = False

    def start_pose(self) -> Pose:
        return self.pose.model_copy(update={f"{self.gimbal_axis}_deg": self.start_deg})

    def end_pose(self) -> Pose:
        return self.pose.model_copy(update={f"{self.gimbal_axis}_deg": self.end_deg})


class SettleDetection(Frozen):
    """A move is settled when every slot's raw gyro is still (see the module docstring)."""

    #: Largest standard deviation of the raw gyro over ``window_s``, any axis, deg/s.
    gyro_sd_max_dps: float = Field(gt=0)
    window_s: float = Field(default=0.1, gt=0)
    #: Longest wait for stillness after a move; None: the gimbal's ``settle_s``.
    ceiling_s: float | None = Field(default=None, ge=0)
    #: Gyro gain for the conversion; None: the station product's nominal gyro gain.
    gyro_dps_per_count: float | None = Field(default=None, gt=0)


class VerifyPhase(Frozen):
    """The routine's last phase: once the solver's fit of the run is back, the station writes it into each
    unit (the product's ``[writer]``; without one the calibration is applied on the line) and reads the
    calibrated output at poses the fit did not use, ``dwell_s`` each. Each pose differs from the one before
    in one gimbal axis, so the move between them is a rotation about one axis whose angle the gyro's
    integral must give (see ``services/calibration/verification.py``)."""

    poses_deg: list[list[float]] = Field(min_length=2)
    dwell_s: float = Field(default=1.0, gt=0)
    #: How long the station waits for the solver's fit (real seconds) before it gives the phase up.
    fit_wait_s: float = Field(default=300.0, gt=0)

    @field_validator("poses_deg")
    @classmethod
    def _one_axis_moves(cls, v: list[list[float]]) -> list[list[float]]:
        for i, p in enumerate(v):
            if len(p) != 3 or not all(np.isfinite(p)):
                raise ValueError(f"verification pose {i} is {p}: every pose is [pan, roll, tilt], three finite "
                                 "numbers of degrees")
        for i in range(1, len(v)):
            turned = [n for n, a, b in zip(AXIS_NAMES, v[i - 1], v[i], strict=True) if a != b]
            if len(turned) != 1:
                raise ValueError(f"verification poses {i - 1} and {i} ({v[i - 1]} -> {v[i]}) differ in "
                                 f"{len(turned)} gimbal axes ({', '.join(turned) or 'none'}); each move of the "
                                 "verification turns one axis, so that the gyro's integral over it can be checked")
        return v

    def poses(self) -> list[Pose]:
        return [Pose(pan_deg=p, roll_deg=r, tilt_deg=t) for p, r, t in self.poses_deg]


def pose_rotation_deg(a: Pose, b: Pose) -> float:
    """The angle between two gimbal poses (the same for any mounting)."""
    return pose_angle_deg((a.pan_deg, a.roll_deg, a.tilt_deg), (b.pan_deg, b.roll_deg, b.tilt_deg))


#: A verification pose nearer than this to a pose the fit uses is that pose again: not independent evidence.
VERIFY_MIN_SEPARATION_DEG = 5.0

Step = Annotated[GridStep | PosesStep | RotationStep, Field(discriminator="kind")]

#: Fields added to the format after routines were first hashed: left out of the digest at their default, so
#: a routine that does not use them keeps its hash.
_NEW_STEP_DEFAULTS: dict[str, object] = {"speed": None, "still_as_static": False}


class Routine(Frozen):
    name: str = "madgwick-2010"
    description: str = ""
    steps: list[Step] = Field(min_length=1)
    #: Settle detection after every move; None: the gimbal's fixed ``settle_s``.
    settle: SettleDetection | None = None
    #: Write the fit into the units and read it back at poses the fit did not use; None: no verification.
    verify: VerifyPhase | None = None

    @model_validator(mode="after")
    def _verify_poses_unused(self) -> Routine:
        if self.verify is None:
            return self
        used: list[tuple[str, Pose]] = []
        for i, step in enumerate(self.steps):
            if isinstance(step, RotationStep):
                used += [(f"step {i}'s start", step.start_pose()), (f"step {i}'s end", step.end_pose())]
            else:
                used += [(f"step {i} pose {j}", p) for j, p in enumerate(step.poses())]
        for k, v in enumerate(self.verify.poses()):
            for where, p in used:
                if (angle := pose_rotation_deg(v, p)) < VERIFY_MIN_SEPARATION_DEG:
                    raise ValueError(f"verification pose {k} {self.verify.poses_deg[k]} is {angle:.1f} deg from "
                                     f"{where} ({_angles(p)}), a pose the fit uses; verification poses must be at "
                                     f"least {VERIFY_MIN_SEPARATION_DEG:g} deg from every one, or they prove nothing "
                                     "the fit did not already see")
        return self

    def digest(self) -> str:
        doc = self.model_dump(mode="json")
        for key in ("settle", "verify"):
            if doc[key] is None:
                del doc[key]
        for step in doc["steps"]:
            for key, default in _NEW_STEP_DEFAULTS.items():
                if key in step and step[key] == default:
                    del step[key]
        canonical = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()

    def segments_expected(self) -> int:
        """Segments of the fit (``RunCompleted``); the verification poses come after and are not counted."""
        return sum(3 if isinstance(s, RotationStep) else len(s.poses()) for s in self.steps)


def _angles(pose: Pose) -> str:
    return f"pan {pose.pan_deg:g}, roll {pose.roll_deg:g}, tilt {pose.tilt_deg:g} deg"


#: The verification of the shipped routines: four poses between the grid's (roll and tilt off its 45 deg
#: steps), each move turning one axis: roll 90 deg, tilt 80 deg, pan 90 deg.
DEFAULT_VERIFY_POSES_DEG = [[0.0, 20.0, 30.0], [0.0, 110.0, 30.0], [0.0, 110.0, -50.0], [90.0, 110.0, -50.0]]


def default_routine(verify: bool = True) -> Routine:
    """The report's script: pan omitted (UK field inclination ~70 deg), roll -180:45:180, tilt -90:45:90,
    1 s means; then 180 deg rotations about x, y and z with 2 s stationary means; then (``verify``) the
    verification of the written calibration at four poses the fit does not use (the report's Figures 5-6).

    The report turns z by the pan axis, about the vertical, where only the magnetometer sees the turn (its
    field's horizontal part). Here z turns by the roll axis with the sensor on its side (tilt 90 deg), about
    a horizontal axis, so gravity measures every rotation's real angle (eq. 7's ``r``)."""
    return Routine(
        name="madgwick-2010",
        description="Madgwick 2010, section 6: 45-pose grid, then x, y, z rotations of 180 deg about horizontal axes",
        steps=[
            GridStep(),
            RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90),
            RotationStep(axis="y", gimbal_axis="tilt", start_deg=-90, end_deg=90),
            RotationStep(axis="z", gimbal_axis="roll", start_deg=-90, end_deg=90, pose=Pose(tilt_deg=90)),
        ],
        verify=VerifyPhase(poses_deg=DEFAULT_VERIFY_POSES_DEG) if verify else None,
    )


def load_routine(path: Path) -> Routine:
    try:
        return Routine.model_validate(tomllib.loads(path.read_text(encoding="utf-8")))
    except OSError as exc:
        raise ConfigError(f"cannot read routine file {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"routine file {path} is not valid TOML: {exc}") from exc
    except ValidationError as exc:
        raise ConfigError(f"routine file {path} is invalid: {describe_validation_error(exc)}") from exc


_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def rotation_sign(step: RotationStep, mounting_deg: tuple[float, float, float]) -> float:
    """+1 or -1: how a positive turn of the gimbal axis turns the sensor about ``step.axis``."""
    p = step.pose
    joint_world = rotation_axis_world(step)
    R = sensor_to_world(p.pan_deg, p.roll_deg, p.tilt_deg, mounting_matrix(*mounting_deg))
    along = float((R.T @ joint_world)[_AXIS_INDEX[step.axis]])
    if abs(along) < 0.99:
        raise LinecalError(
            f"rotation about sensor {step.axis} by the {step.gimbal_axis} axis at {p} does not turn the sensor "
            f"about {step.axis} (alignment {along:+.2f}); pick the gimbal axis and pose that do."
        )
    return 1.0 if along > 0 else -1.0


def quantised_turn(step: RotationStep, gimbal: GimbalConfig) -> tuple[float, float]:
    """The angle a rotation's quantised targets really turn, signed as the sensor turns (what the agent
    states for eq. 7), and its span on the gimbal axis (deg)."""
    ax = gimbal.axis(step.gimbal_axis)
    span = ax.to_deg(ax.to_qus(step.end_deg, step.gimbal_axis)) - ax.to_deg(ax.to_qus(step.start_deg, step.gimbal_axis))
    return rotation_sign(step, gimbal.mounting_deg) * span, abs(span)


class RoutineCheck(Frozen):
    poses: int
    rotations: int
    segments: int
    cycle_time_s: float
    problems: list[str]


@dataclass(frozen=True)
class PlannedPose:
    """A static pose of the accelerometer and magnetometer fits and how long its samples are averaged."""

    pose: Pose
    seconds: float
    label: str


@dataclass(frozen=True)
class PlannedRotation:
    """A gyro rotation and how long its rotation segment lasts (from the end of the still window before it
    to the end of the settle after the move: the samples eq. 7 integrates)."""

    step: RotationStep
    move_s: float
    label: str


@dataclass(frozen=True)
class RoutinePlan:
    static: list[PlannedPose]
    rotations: list[PlannedRotation]
    #: Estimated time of one run: every move (the slowest axis, half a poll, the settle), dwell and still
    #: window, the verification's included (not the wait for the solver's fit before it).
    cycle_s: float
    #: The verification phase's share of ``cycle_s``.
    verify_s: float = 0.0


def plan_routine(routine: Routine, gimbal: GimbalConfig, servos: ServoTiming | None = None) -> RoutinePlan:
    """The routine's static poses, rotations and cycle time, as the agent runs them: a move lasts as long
    as the slowest axis's pulse ramp (the step's rotation speed where it gives one), then half a poll of
    the Maestro and the settle time. With settle detection (``[settle]``) the settle is the servos' lag
    behind a ramp faster than their slew and their ring-down (``servos``, when known), rounded up to whole
    detection windows, plus one window; the run's first move, before any still reference, waits the
    ceiling, and so do both moves of a rotation and the verification's (as the agent waits them). A simulated
    run of the report's routine took 96.7 s of station time (predicted 96.7 s), its rotations 501-502 and 287
    samples (predicted 503 and 289)."""
    detect = routine.settle
    ceiling_s = gimbal.settle_s if detect is None or detect.ceiling_s is None else detect.ceiling_s
    here = Pose()
    static: list[PlannedPose] = []
    rotations: list[PlannedRotation] = []
    t = 0.0
    still_seen = False

    def move(to: Pose, speeds: dict[str, int] | None = None, whole_settle: bool = False) -> float:
        nonlocal here
        ramp, lag = pulse_ramp_s(gimbal, here, to, servos, speeds)
        here = to
        if detect is None:
            settle = gimbal.settle_s
        elif whole_settle or not still_seen:
            settle = ceiling_s
        else:
            settle = detected_settle_s(detect.window_s, ceiling_s, lag + (servos.ring_s if servos else 0.0))
        # the agent sees the move done at its first poll after the ramp ends: half a poll later on average
        return ramp + gimbal.poll_s / 2 + settle

    for i, step in enumerate(routine.steps):
        if isinstance(step, RotationStep):
            label = f"step {i} rotation {step.axis} ({step.gimbal_axis})"
            # both moves of a rotation settle for the whole ceiling, as the agent does (Motion.rotate)
            t += move(step.start_pose(), whole_settle=True) + step.still_s
            still_seen = True
            speeds: dict[str, int] | None = None if step.speed is None else {step.gimbal_axis: step.speed}
            move_s = move(step.end_pose(), speeds, whole_settle=True)
            t += move_s + step.still_s
            rotations.append(PlannedRotation(step, move_s, label))
            if step.still_as_static:
                static.append(PlannedPose(step.start_pose(), step.still_s, f"{label}, still before"))
                static.append(PlannedPose(step.end_pose(), step.still_s, f"{label}, still after"))
        else:
            for j, p in enumerate(step.poses()):
                t += move(p) + step.dwell_s
                still_seen = True
                static.append(PlannedPose(p, step.dwell_s, f"step {i} {step.kind} pose {j}"))
    t_fit = t
    if routine.verify is not None:
        for p in routine.verify.poses():
            # the verification's moves settle for the whole ceiling (the agent measures the move's gyro)
            t += move(p, whole_settle=True) + routine.verify.dwell_s
    return RoutinePlan(static=static, rotations=rotations, cycle_s=t, verify_s=t - t_fit)


def rotation_axis_world(step: RotationStep) -> FloatArray:
    """The gimbal joint's axis of a rotation step in the world frame (the joint is fixed in the frames
    after it, so the pose along the joint does not matter)."""
    p = step.pose
    axis = {"pan": np.array([0.0, 0.0, 1.0]), "roll": rot_z(p.pan_deg) @ np.array([1.0, 0, 0]),
            "tilt": rot_z(p.pan_deg) @ rot_x(p.roll_deg) @ np.array([0.0, 1.0, 0])}[step.gimbal_axis]
    return np.asarray(axis, dtype=float)


class SensorNoise(Frozen):
    """White noise per sample of the station's units (output units) and their sample rate, for the
    prediction of a routine's accuracy; the defaults are the simulated units' (``stations/sim/truth.py``)."""

    rate_hz: float = Field(default=256.0, gt=0)
    accel_mps2: float = Field(default=0.033, gt=0)
    mag: float = Field(default=0.006, gt=0)
    gyro_dps: float = Field(default=0.11, gt=0)


def check_routine(routine: Routine, gimbal: GimbalConfig, servos: ServoTiming | None = None) -> RoutineCheck:
    """Every pose inside the gimbal's limits; pose count and an estimate of the cycle time."""
    problems: list[str] = []
    directions: list[np.ndarray] = []
    M = mounting_matrix(*gimbal.mounting_deg)

    def check(p: Pose, where: str) -> None:
        try:
            gimbal.targets(p)
        except AngleOutOfRangeError as exc:
            problems.append(f"{where}: {exc}")

    poses = rotations = 0
    for i, step in enumerate(routine.steps):
        if isinstance(step, GridStep | PosesStep):
            for p in step.poses():
                check(p, f"step {i} ({step.kind})")
                poses += 1
        else:
            rotations += 1
            try:
                rotation_sign(step, gimbal.mounting_deg)
            except LinecalError as exc:
                problems.append(f"step {i}: {exc}")
            check(step.start_pose(), f"step {i} (rotation {step.axis})")
            check(step.end_pose(), f"step {i} (rotation {step.axis})")
            if step.start_deg == step.end_deg:
                problems.append(f"step {i} (rotation {step.axis}): start and end angle are equal")
    if routine.verify is not None:
        for j, p in enumerate(routine.verify.poses()):
            check(p, f"verification pose {j}")
    plan = plan_routine(routine, gimbal, servos)
    for planned in plan.static:  # grid and poses steps, and the still windows used as static poses
        p = planned.pose
        R = sensor_to_world(p.pan_deg, p.roll_deg, p.tilt_deg, M)
        directions.append(R.T @ np.array([0.0, 0.0, 1.0]))
    if directions:
        # Eq. 6 needs every sensor axis turned towards and away from gravity (coverage of the sphere).
        d = np.asarray(directions)
        for a, name in enumerate("xyz"):
            if d[:, a].max() < 0.5 or d[:, a].min() > -0.5:
                problems.append(f"coverage: the routine never turns sensor {name} towards and away from "
                                f"gravity at its static poses (its component spans {d[:, a].min():+.2f}.."
                                f"{d[:, a].max():+.2f} g); the {name} gain and bias would be poorly determined. "
                                "Add poses.")
    return RoutineCheck(poses=poses, rotations=rotations, segments=routine.segments_expected(),
                        cycle_time_s=round(plan.cycle_s, 1), problems=problems)
