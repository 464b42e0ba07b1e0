"""The calibration routine (the report's command script, section 6) as a declarative TOML file.

Two kinds of step: a ``grid`` of static poses whose samples are averaged (``dwell_s`` each, after the
gimbal settles), and a gyro ``rotation`` of one gimbal axis from ``start_deg`` to ``end_deg`` with a
stationary mean of ``still_s`` before and after. Grid loops nest pan, roll, tilt as in the report.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from shared.errors import ConfigError, LinecalError
from shared.fileconfig import describe_validation_error
from shared.kinematics import mounting_matrix, rot_x, rot_z, sensor_to_world
from shared.wire.messages import Pose
from stations.gimbal import AXIS_NAMES, AngleOutOfRangeError, GimbalConfig


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Span(_Model):
    """``start:step:stop`` inclusive, as in the report's ``-180 : 45 : 180``."""

    start: float
    stop: float
    step: float = Field(gt=0)

    def values(self) -> list[float]:
        n = int(np.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return [float(self.start + i * self.step) for i in range(max(n, 0))]


Angles = list[float] | Span


class GridStep(_Model):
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


class RotationStep(_Model):
    kind: Literal["rotation"] = "rotation"
    #: The sensor axis this rotation turns about (with the default mounting: roll x, tilt y, pan z).
    axis: Literal["x", "y", "z"]
    gimbal_axis: Literal["pan", "roll", "tilt"]
    start_deg: float
    end_deg: float
    still_s: float = Field(default=2.0, gt=0)
    #: The other axes' angles during the rotation.
    pose: Pose = Pose()

    def start_pose(self) -> Pose:
        return self.pose.model_copy(update={f"{self.gimbal_axis}_deg": self.start_deg})

    def end_pose(self) -> Pose:
        return self.pose.model_copy(update={f"{self.gimbal_axis}_deg": self.end_deg})


Step = Annotated[GridStep | RotationStep, Field(discriminator="kind")]


class Routine(_Model):
    name: str = "madgwick-2010"
    description: str = ""
    steps: list[Step] = Field(min_length=1)

    def digest(self) -> str:
        canonical = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()

    def segments_expected(self) -> int:
        return sum(len(s.poses()) if isinstance(s, GridStep) else 3 for s in self.steps)


def default_routine() -> Routine:
    """The report's script: pan omitted (UK field inclination ~70 deg), roll -180:45:180, tilt -90:45:90,
    1 s means; then 180 deg rotations about x, y and z with 2 s stationary means."""
    return Routine(
        name="madgwick-2010",
        description="Madgwick 2010, section 6: 45-pose grid, then x, y, z rotations of 180 deg",
        steps=[
            GridStep(),
            RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90),
            RotationStep(axis="y", gimbal_axis="tilt", start_deg=-90, end_deg=90),
            RotationStep(axis="z", gimbal_axis="pan", start_deg=-90, end_deg=90),
        ],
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
    joint_world = {"pan": np.array([0.0, 0.0, 1.0]), "roll": rot_z(p.pan_deg) @ np.array([1.0, 0, 0]),
                   "tilt": rot_z(p.pan_deg) @ rot_x(p.roll_deg) @ np.array([0.0, 1.0, 0])}[step.gimbal_axis]
    # the joint axis is fixed in the frames after it, so the pose along the joint does not matter
    R = sensor_to_world(p.pan_deg, p.roll_deg, p.tilt_deg, mounting_matrix(*mounting_deg))
    along = float((R.T @ joint_world)[_AXIS_INDEX[step.axis]])
    if abs(along) < 0.99:
        raise LinecalError(
            f"rotation about sensor {step.axis} by the {step.gimbal_axis} axis at {p} does not turn the sensor "
            f"about {step.axis} (alignment {along:+.2f}); pick the gimbal axis and pose that do."
        )
    return 1.0 if along > 0 else -1.0


class RoutineCheck(_Model):
    poses: int
    rotations: int
    segments: int
    cycle_time_s: float
    problems: list[str]


def _axis_dps(gimbal: GimbalConfig, name: str) -> float | None:
    ax = gimbal.axis(name)
    if ax.speed == 0:
        return None
    us_per_s = ax.speed * 0.25 / 0.010
    return us_per_s * abs(ax.deg_per_us)  # a reversed axis turns as fast


def check_routine(routine: Routine, gimbal: GimbalConfig) -> RoutineCheck:
    """Every pose inside the gimbal's limits; pose count and an estimate of the cycle time."""
    problems: list[str] = []
    poses = rotations = 0
    t = 0.0
    here = Pose()

    def move(to: Pose) -> float:
        nonlocal here
        times = []
        for n in AXIS_NAMES:
            d = abs(getattr(to, f"{n}_deg") - getattr(here, f"{n}_deg"))
            dps = _axis_dps(gimbal, n)
            times.append(d / dps if dps else (0.2 if d else 0.0))
        here = to
        return max(times) + gimbal.settle_s

    directions: list[np.ndarray] = []
    M = mounting_matrix(*gimbal.mounting_deg)

    def check(p: Pose, where: str) -> None:
        try:
            gimbal.targets(p)
        except AngleOutOfRangeError as exc:
            problems.append(f"{where}: {exc}")

    for i, step in enumerate(routine.steps):
        if isinstance(step, GridStep):
            for p in step.poses():
                check(p, f"step {i} (grid)")
                R = sensor_to_world(p.pan_deg, p.roll_deg, p.tilt_deg, M)
                directions.append(R.T @ np.array([0.0, 0.0, 1.0]))
                t += move(p) + step.dwell_s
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
            t += move(step.start_pose()) + step.still_s + move(step.end_pose()) + step.still_s
    if directions:
        # Eq. 6 needs every sensor axis turned towards and away from gravity (coverage of the sphere).
        d = np.asarray(directions)
        for a, name in enumerate("xyz"):
            if d[:, a].max() < 0.5 or d[:, a].min() > -0.5:
                problems.append(f"coverage: the grid never turns sensor {name} towards and away from gravity "
                                f"(its component spans {d[:, a].min():+.2f}..{d[:, a].max():+.2f} g); the "
                                f"{name} gain and bias would be poorly determined. Add poses.")
    return RoutineCheck(poses=poses, rotations=rotations, segments=routine.segments_expected(),
                        cycle_time_s=round(t, 1), problems=problems)
