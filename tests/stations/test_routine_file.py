"""A routine written back as TOML reads back as the same routine, comments and all."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from shared.wire.messages import Pose
from stations.routine import (
    GridStep,
    PosesStep,
    RotationStep,
    Routine,
    SettleDetection,
    Span,
    VerifyPhase,
    default_routine,
    load_routine,
)
from stations.routine_file import routine_toml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _again(routine: Routine) -> Routine:
    return Routine.model_validate(tomllib.loads(routine_toml(routine)))


@pytest.mark.parametrize("name", ["routine.toml", "routine-fast.toml", "routine-30s.toml"])
def test_the_shipped_routines_read_back_the_same(name: str) -> None:
    shipped = load_routine(DEPLOY / name)
    assert _again(shipped) == shipped
    assert _again(shipped).digest() == shipped.digest()


def test_every_field_of_the_format_and_the_comments() -> None:
    r = Routine(name='a "quoted" name', description="d", settle=SettleDetection(
        gyro_sd_max_dps=0.25, window_s=0.05, ceiling_s=0.4, gyro_dps_per_count=0.015),
        steps=[GridStep(roll_deg=Span(start=-90, stop=90, step=45), tilt_deg=[0.0, 45.5], dwell_s=0.35),
               PosesStep(poses_deg=[[0, 45, 0], [90, -45, 12.5]], dwell_s=1.0),
               RotationStep(axis="z", gimbal_axis="roll", start_deg=135, end_deg=-45, still_s=1.3,
                            pose=Pose(pan_deg=90, tilt_deg=-90), speed=6, still_as_static=True)],
        verify=VerifyPhase(poses_deg=[[0, 20, 30], [0, 110, 30]], dwell_s=0.25, fit_wait_s=60))
    text = routine_toml(r, header="why\n\nand how", notes={2: "gyro z"})
    assert text.startswith("# why\n#\n# and how\n")
    assert "# gyro z\n[[steps]]\nkind = \"rotation\"" in text
    assert _again(r) == r


def test_long_comments_are_wrapped() -> None:
    text = routine_toml(default_routine(), header="word " * 100)
    assert max(len(line) for line in text.splitlines() if line.startswith("#")) <= 116
    assert Routine.model_validate(tomllib.loads(text)) == default_routine()
