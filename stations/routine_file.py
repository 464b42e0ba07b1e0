"""A routine written back as the TOML file ``load_routine`` reads (``linecal routine design`` writes its design
with it), with comments: a header, and a line or two before any step."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence

from shared.wire.messages import Pose
from stations.routine import GridStep, PosesStep, RotationStep, Routine, Span


def _num(x: float) -> str:
    """A number as TOML reads it back exactly: an integer where it is one, else its shortest repr."""
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _angles(a: list[float] | Span) -> str:
    if isinstance(a, Span):
        return f"{{ start = {_num(a.start)}, stop = {_num(a.stop)}, step = {_num(a.step)} }}"
    return "[" + ", ".join(_num(v) for v in a) + "]"


def _poses(poses: Sequence[Sequence[float]]) -> str:
    return "[" + ", ".join("[" + ", ".join(_num(v) for v in p) + "]" for p in poses) + "]"


def _pose(p: Pose) -> str:
    parts = [f"{n}_deg = {_num(getattr(p, f'{n}_deg'))}" for n in ("pan", "roll", "tilt") if getattr(p, f"{n}_deg")]
    return "{ " + ", ".join(parts) + " }" if parts else "{}"


def _comment(text: str) -> list[str]:
    """``text`` as comment lines, each of its lines wrapped at the code's width."""
    return [f"# {part}".rstrip() for line in text.splitlines()
            for part in (textwrap.wrap(line, 114, break_on_hyphens=False) or [""])]


def routine_toml(routine: Routine, header: str = "", notes: Mapping[int, str] | None = None) -> str:
    """``routine`` as TOML; ``header`` a comment at the top, ``notes`` a comment before step ``i``."""
    out = [*_comment(header), f"name = {_str(routine.name)}", f"description = {_str(routine.description)}"]
    if routine.settle is not None:
        s = routine.settle
        out += ["", "[settle]", f"gyro_sd_max_dps = {_num(s.gyro_sd_max_dps)}", f"window_s = {_num(s.window_s)}"]
        if s.ceiling_s is not None:
            out.append(f"ceiling_s = {_num(s.ceiling_s)}")
        if s.gyro_dps_per_count is not None:
            out.append(f"gyro_dps_per_count = {_num(s.gyro_dps_per_count)}")
    for i, step in enumerate(routine.steps):
        out += ["", *_comment((notes or {}).get(i, "")), "[[steps]]", f"kind = {_str(step.kind)}"]
        if isinstance(step, GridStep):
            out += [f"pan_deg = {_angles(step.pan_deg)}", f"roll_deg = {_angles(step.roll_deg)}",
                    f"tilt_deg = {_angles(step.tilt_deg)}", f"dwell_s = {_num(step.dwell_s)}"]
        elif isinstance(step, PosesStep):
            out += [f"poses_deg = {_poses(step.poses_deg)}", f"dwell_s = {_num(step.dwell_s)}"]
        elif isinstance(step, RotationStep):
            out += [f"axis = {_str(step.axis)}", f"gimbal_axis = {_str(step.gimbal_axis)}",
                    f"start_deg = {_num(step.start_deg)}", f"end_deg = {_num(step.end_deg)}",
                    f"still_s = {_num(step.still_s)}", f"pose = {_pose(step.pose)}"]
            if step.speed is not None:
                out.append(f"speed = {step.speed}")
            if step.still_as_static:
                out.append("still_as_static = true")
    if routine.verify is not None:
        v = routine.verify
        out += ["", "[verify]", f"poses_deg = {_poses(v.poses_deg)}", f"dwell_s = {_num(v.dwell_s)}",
                f"fit_wait_s = {_num(v.fit_wait_s)}"]
    return "\n".join(out) + "\n"
