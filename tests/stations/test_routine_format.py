"""The routine format's fast-routine parts: ``poses`` steps, ``[settle]``, a rotation's speed and
``still_as_static``; ordering poses for servo travel; the shipped fast routine."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.errors import ConfigError
from shared.wire.messages import Pose
from stations.config import load_station
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import move_time_s, order_for_travel, travel_s
from stations.routine import (
    PosesStep,
    RotationStep,
    Routine,
    check_routine,
    default_routine,
    load_routine,
)

FAST = Path(__file__).resolve().parents[2] / "deploy" / "routine-fast.toml"
#: The report's routine's digest before the format grew: a routine that does not use the new fields keeps it.
REPORT_DIGEST = "sha256:f944b0199e80647f495db2d98bd09c8ac2525c6a5990755583273ae60aefce02"


def _load(tmp_path: Path, text: str) -> Routine:
    f = tmp_path / "r.toml"
    f.write_text(text)
    return load_routine(f)


def test_a_poses_step_loads_in_the_order_given(tmp_path: Path) -> None:
    r = _load(tmp_path, """
name = "p"
[settle]
gyro_sd_max_dps = 0.25
window_s = 0.05
[[steps]]
kind = "poses"
poses_deg = [[0, 90, 0], [0, -90, 45], [-180, 180, -90]]
dwell_s = 0.75
[[steps]]
kind = "rotation"
axis = "x"
gimbal_axis = "roll"
start_deg = -90
end_deg = 90
speed = 7
still_as_static = true
""")
    step, rot = r.steps
    assert isinstance(step, PosesStep) and isinstance(rot, RotationStep)
    assert step.poses() == [Pose(roll_deg=90), Pose(roll_deg=-90, tilt_deg=45),
                            Pose(pan_deg=-180, roll_deg=180, tilt_deg=-90)]
    assert step.dwell_s == 0.75 and rot.speed == 7 and rot.still_as_static
    assert r.settle is not None and r.settle.gyro_sd_max_dps == 0.25 and r.settle.window_s == 0.05
    assert r.segments_expected() == 3 + 3


@pytest.mark.parametrize(("poses", "says"), [
    ("[[0, 90]]", "pose 0 is [0.0, 90.0]: every pose is [pan, roll, tilt] in degrees, three numbers"),
    ("[[0, 0, 0], [0, 90, 0, 1]]", "pose 1 is"),
    ("[[0, nan, 0]]", "finite number of degrees"),
    ("[[0, 90, 0], [0, 90, 0]]", "poses 0 and 1 are the same pose"),
    ("[]", "poses_deg"),
])
def test_bad_poses_are_refused_naming_the_pose(tmp_path: Path, poses: str, says: str) -> None:
    with pytest.raises(ConfigError, match="is invalid") as exc:
        _load(tmp_path, f'[[steps]]\nkind = "poses"\nposes_deg = {poses}\n')
    assert says in str(exc.value)


def test_poses_outside_the_gimbal_are_problems_of_the_check(tmp_path: Path) -> None:
    r = _load(tmp_path, '[[steps]]\nkind = "poses"\nposes_deg = [[0, 0, 0], [0, 0, 120]]\n')
    problems = check_routine(r, GimbalConfig()).problems
    assert "step 0 (poses)" in problems[0] and "tilt angle 120" in problems[0]


@pytest.mark.parametrize("table", ["gyro_sd_max_dps = 0", "gyro_sd_max_dps = 0.2\nwindow_s = -1",
                                   "window_s = 0.1", "gyro_sd_max_dps = 0.2\nsettle_s = 1"])
def test_a_bad_settle_table_is_refused(tmp_path: Path, table: str) -> None:
    with pytest.raises(ConfigError, match="settle"):
        _load(tmp_path, f'[settle]\n{table}\n[[steps]]\nkind = "poses"\nposes_deg = [[0, 0, 0]]\n')


def test_a_rotation_speed_of_zero_is_refused(tmp_path: Path) -> None:
    # speed 0 lets the pulse jump: the move would look complete while the servo still slews
    with pytest.raises(ConfigError, match="speed"):
        _load(tmp_path, '[[steps]]\nkind = "rotation"\naxis = "x"\ngimbal_axis = "roll"\nstart_deg = -90\n'
                        'end_deg = 90\nspeed = 0\n')


def test_routines_without_the_new_fields_keep_their_digest() -> None:
    assert default_routine(verify=False).digest() == REPORT_DIGEST
    changed = default_routine().model_copy(update={"steps": [
        *default_routine().steps[:3],
        RotationStep(axis="z", gimbal_axis="pan", start_deg=-90, end_deg=90, still_as_static=True)]})
    assert changed.digest() != REPORT_DIGEST  # a routine that uses them is another routine


def test_move_time_is_the_slowest_axis_at_its_speed() -> None:
    g = GimbalConfig()
    roll_dps = 6 * 0.25 / 0.010 * 360 / 496  # speed 6 over 1248..1744 us for 360 deg
    tilt_dps = 100 * 0.25 / 0.010 * 180 / 2048
    assert move_time_s(g, Pose(), Pose(roll_deg=90)) == pytest.approx(90 / roll_dps)
    assert move_time_s(g, Pose(), Pose(tilt_deg=90)) == pytest.approx(90 / tilt_dps)
    assert move_time_s(g, Pose(), Pose(roll_deg=30, tilt_deg=90)) == pytest.approx(90 / tilt_dps)
    assert move_time_s(g, Pose(), Pose(roll_deg=60, tilt_deg=90)) == pytest.approx(60 / roll_dps)


def test_order_for_travel_shortens_a_bad_order_and_keeps_the_poses() -> None:
    g = GimbalConfig()
    poses = [Pose(roll_deg=r) for r in (180, -180, 90, -90, 0)] + [Pose(roll_deg=45, tilt_deg=90)]
    ordered = order_for_travel(poses, g)
    assert sorted(ordered, key=repr) == sorted(poses, key=repr)
    assert travel_s(ordered, g) < travel_s(poses, g)
    # the best open path from home: out to one end of the roll range, then across to the other
    roll_dps = 6 * 0.25 / 0.010 * 360 / 496
    assert travel_s(ordered, g) == pytest.approx((45 + 135 + 360) / roll_dps, rel=1e-6)


def test_the_shipped_fast_routine_is_valid_and_uses_its_still_windows() -> None:
    r = load_routine(FAST)
    assert check_routine(r, GimbalConfig()).problems == []
    rotations = [s for s in r.steps if isinstance(s, RotationStep)]
    assert sorted(s.axis for s in rotations) == ["x", "y", "z"]
    assert all(s.still_as_static for s in rotations) and r.settle is not None


def test_a_station_file_selects_the_fast_routine(tmp_path: Path) -> None:
    (tmp_path / "routine-fast.toml").write_text(FAST.read_text())
    station = tmp_path / "station.toml"
    station.write_text('station = "g1"\nroutine_file = "routine-fast.toml"\n'
                       '[[slots]]\nslot = 0\nport = "/dev/ttyUSB0"\n')
    assert load_station(station).routine() == load_routine(FAST)
    assert load_station(station).routine().digest() != default_routine().digest()


def test_verification_poses_must_be_poses_the_fit_does_not_use(tmp_path: Path) -> None:
    grid = '[[steps]]\nkind = "grid"\nroll_deg = [0, 90]\ntilt_deg = [0, 45]\n'
    ok = _load(tmp_path, grid + '[verify]\nposes_deg = [[0, 20, 20], [0, 60, 20]]\n')
    assert ok.verify is not None and len(ok.verify.poses()) == 2
    assert ok.digest() != _load(tmp_path, grid).digest()  # verifying is another routine
    # about 3 deg from the grid's (0, 0, 45): the fit saw that pose, it proves nothing new
    with pytest.raises(ConfigError, match=r"verification pose 1 \[0.0, 3.0, 44.0\] is 3.\d deg from step 0 pose 1"):
        _load(tmp_path, grid + '[verify]\nposes_deg = [[0, 3, 20], [0, 3, 44]]\n')


def test_each_verification_move_turns_one_axis(tmp_path: Path) -> None:
    grid = '[[steps]]\nkind = "grid"\nroll_deg = [0, 90]\ntilt_deg = [0, 45]\n'
    with pytest.raises(ConfigError, match=r"differ in 2 gimbal axes \(roll, tilt\)"):
        _load(tmp_path, grid + '[verify]\nposes_deg = [[0, 20, 20], [0, 60, 30]]\n')
    with pytest.raises(ConfigError, match=r"differ in 0 gimbal axes"):
        _load(tmp_path, grid + '[verify]\nposes_deg = [[0, 20, 20], [0, 20, 20]]\n')
