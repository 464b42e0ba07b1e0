"""``linecal routine check``'s prediction: cycle time from the servo speeds, units per hour, the sd it
prints (the Monte-Carlo agreement is tests/services/calibration/test_design.py), the worst parameter
against a product, the site's excitation report and the options."""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import numpy as np
import pytest

from linecal.cli import main
from linecal.routine_check import routine_prediction
from linecal.routine_cli import parse_site
from services.calibration.design import Noise, Nominal, StaticPose, field_prediction
from shared.kinematics import sensor_to_world
from shared.product import builtin_path, builtin_product
from shared.site import Site
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import ServoTiming
from stations.routine import (
    GridStep,
    PosesStep,
    RotationStep,
    Routine,
    SensorNoise,
    SettleDetection,
    default_routine,
    plan_routine,
)
from stations.sim.truth import UnitSpread
from stations.sim.world import SimConfig

GIMBAL = GimbalConfig()
#: Roll and pan (HS-785HB, Maestro speed 6): 6 x 0.25 us per 10 ms over 496 us for 360 deg.
ROLL_DPS = 6 * 0.25 / 0.010 * 360 / 496
#: Tilt (HS-645MG, speed 100): over 2048 us for 180 deg.
TILT_DPS = 100 * 0.25 / 0.010 * 180 / 2048
MOVE_EXTRA_S = 0.3 + 0.01  # the gimbal's settle time and half a Maestro poll


def test_cycle_time_is_every_move_dwell_and_still_window() -> None:
    r = Routine(steps=[GridStep(roll_deg=[90.0], tilt_deg=[0.0, 45.0], dwell_s=1.5),
                       RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=2.0)])
    plan = plan_routine(r, GIMBAL)
    expected = (90 / ROLL_DPS + MOVE_EXTRA_S + 1.5) + (45 / TILT_DPS + MOVE_EXTRA_S + 1.5) \
        + (180 / ROLL_DPS + MOVE_EXTRA_S + 2.0) + (180 / ROLL_DPS + MOVE_EXTRA_S + 2.0)
    assert plan.cycle_s == pytest.approx(expected, rel=1e-9)
    assert plan.rotations[0].move_s == pytest.approx(180 / ROLL_DPS + MOVE_EXTRA_S, rel=1e-9)
    assert [p.seconds for p in plan.static] == [1.5, 1.5]  # the still windows are not static poses here


def test_rotation_speed_still_windows_as_poses_and_settle_detection() -> None:
    fast = RotationStep(axis="x", gimbal_axis="roll", start_deg=-90, end_deg=90, still_s=1.0, speed=12,
                        still_as_static=True)
    plan = plan_routine(Routine(steps=[fast]), GIMBAL)
    assert plan.rotations[0].move_s == pytest.approx(180 / (2 * ROLL_DPS) + MOVE_EXTRA_S, rel=1e-9)
    assert [(p.pose.roll_deg, p.seconds) for p in plan.static] == [(-90.0, 1.0), (90.0, 1.0)]
    after = PosesStep(poses_deg=[[0.0, 45.0, 0.0]], dwell_s=1.0)
    settled = Routine(steps=[fast, after], settle=SettleDetection(gyro_sd_max_dps=0.5, window_s=0.1))
    servos = ServoTiming(slew_dps={}, ring_s=0.05)
    # a rotation's moves wait the whole settle time, as the agent does (eq. 7 integrates the rotation alone)
    assert plan_routine(settled, GIMBAL, servos).rotations[0].move_s == pytest.approx(
        180 / (2 * ROLL_DPS) + MOVE_EXTRA_S, rel=1e-9)
    # the static move after it: whole detection windows once the servo has rung down (0.05 s: the second
    # 0.1 s window), not the fixed 0.3 s
    first = 90 / ROLL_DPS + MOVE_EXTRA_S + 1.0
    assert plan_routine(settled, GIMBAL, servos).cycle_s == pytest.approx(
        first + 180 / (2 * ROLL_DPS) + MOVE_EXTRA_S + 1.0 + 45 / ROLL_DPS + 0.2 + 0.01 + 1.0, rel=1e-9)
    capped = Routine(steps=[fast], settle=SettleDetection(gyro_sd_max_dps=0.5, window_s=0.5, ceiling_s=0.2))
    assert plan_routine(capped, GIMBAL, servos).rotations[0].move_s == pytest.approx(
        180 / (2 * ROLL_DPS) + 0.2 + 0.01, rel=1e-9)


def test_an_unlimited_axis_moves_at_the_servos_slew_rate_when_known() -> None:
    free = GimbalConfig(tilt=GIMBAL.tilt.model_copy(update={"speed": 0}))
    r = Routine(steps=[GridStep(roll_deg=[0.0], tilt_deg=[90.0])])
    assert plan_routine(r, free, ServoTiming(slew_dps={"tilt": 180.0})).cycle_s == pytest.approx(
        0.5 + MOVE_EXTRA_S + 1.0, rel=1e-9)


def test_noise_defaults_are_the_simulated_units() -> None:
    spread, sim, noise = UnitSpread(), SimConfig(), SensorNoise()
    assert (noise.accel_mps2, noise.mag, noise.gyro_dps, noise.rate_hz) == (
        spread.accel_noise_mps2, spread.mag_noise, spread.gyro_noise_dps, sim.rate_hz)
    assert Noise() == Noise(noise.accel_mps2, noise.mag, noise.gyro_dps, noise.rate_hz)


def test_report_units_per_hour_and_the_gyro_formula() -> None:
    doc = routine_prediction(default_routine(), GIMBAL, SensorNoise(), None, None, 2)
    assert doc["units_per_hour"] == pytest.approx(2 * 3600 / doc["cycle_s"], rel=2e-3)
    # eq. 7-8 by hand for the tilt rotation: n rotation samples, 512 still samples either side
    move_s = 180 / TILT_DPS + MOVE_EXTRA_S
    n = round(move_s * 256)
    rel = 0.11 / 256 * math.sqrt(n + (n / 2) ** 2 * (2 / 512)) / 180
    assert doc["predicted_sd_rel"]["gyro"][1] == pytest.approx(rel, rel=1e-3)
    assert doc["predicted_sd"]["gyro"]["gain"][1] == pytest.approx(rel / 65.5, rel=1e-3)
    # the bias: the mean of six still windows of 512 samples
    assert doc["predicted_sd"]["gyro"]["bias"] == pytest.approx([0.11 * math.sqrt(6 / 512) / 6] * 3, rel=1e-9)


def test_field_sd_scales_with_noise_and_averaging() -> None:
    poses = [StaticPose(sensor_to_world(0, r, t, np.eye(3)), 256)
             for r in range(-180, 180, 45) for t in range(-90, 91, 45)]
    base = field_prediction(poses, [0, 0, 1.0], 9.81, (6e-4,) * 3, 0.033)
    noisy = field_prediction(poses, [0, 0, 1.0], 9.81, (6e-4,) * 3, 0.066)
    longer = field_prediction([StaticPose(p.R_world_sensor, 1024) for p in poses], [0, 0, 1.0], 9.81,
                              (6e-4,) * 3, 0.033)
    assert noisy.bias == pytest.approx([2 * b for b in base.bias], rel=1e-9)
    assert longer.gain == pytest.approx([g / 2 for g in base.gain], rel=1e-9)
    doubled = field_prediction(poses, [0, 0, 1.0], 9.81, (1.2e-3,) * 3, 0.033)
    assert doubled.gain_rel() == pytest.approx(base.gain_rel(), rel=1e-9)


def test_worst_parameter_against_the_product() -> None:
    product = builtin_product("sim-imu")
    doc = routine_prediction(default_routine(), GIMBAL, SensorNoise(), None, product, 1)
    worst = doc["worst"]
    assert worst is not None and worst["ratio"] < 1  # the report's routine meets the simulated product
    assert worst["ratio"] == pytest.approx(worst["sd"] / worst["limit"], rel=1e-12)
    tight = product.model_copy(update={"mag": product.mag.model_copy(update={"bias_sd_max": 1e-5})})
    tight_doc = routine_prediction(default_routine(), GIMBAL, SensorNoise(), None, tight, 1)
    assert tight_doc["worst"]["parameter"].startswith("mag.bias_")
    assert tight_doc["worst"]["ratio"] > 5
    # the product's nominal gain scales the absolute gain sd
    assert Nominal.from_limits(product.limits()).gyro == (1.5267e-2,) * 3
    assert Nominal.from_limits(None, gravity_mps2=9.78).accel == (9.78 / 16384,) * 3


def test_two_sites_give_different_gravity_and_excitation() -> None:
    # the report's own z rotation, by pan (the shipped routines turn z by roll, about a horizontal axis)
    r = default_routine().model_copy(update={"steps": [
        *default_routine().steps[:3], RotationStep(axis="z", gimbal_axis="pan", start_deg=-90, end_deg=90)]})
    equator = routine_prediction(r, GIMBAL, SensorNoise(), Site(latitude_deg=0.0, date=dt.date(2026, 6, 1)), None, 1)
    north = routine_prediction(r, GIMBAL, SensorNoise(), Site(latitude_deg=60.0, date=dt.date(2026, 6, 1)), None, 1)
    assert equator["gravity_mps2"] == pytest.approx(9.7803, abs=1e-4)
    assert north["gravity_mps2"] == pytest.approx(9.8191, abs=1e-4)
    assert north["inclination_deg"] > 65 > -20 > equator["inclination_deg"]
    # the pan rotation: gravity never turns, and the near-vertical northern field barely does
    assert any("rotation z (pan)" in n for n in north["excitation"])
    assert equator["excitation"] == []
    # a relative gain sd does not depend on the field's magnitude, a bias sd does
    assert north["predicted_sd_rel"]["accel"] == pytest.approx(equator["predicted_sd_rel"]["accel"], rel=1e-2)


def test_a_grid_that_never_turns_an_axis_is_poorly_excited() -> None:
    flat = Routine(steps=[GridStep(roll_deg=[0.0, 90.0, 180.0, -90.0], tilt_deg=[0.0])])
    doc = routine_prediction(flat, GIMBAL, SensorNoise(), None, None, 1)
    assert any(n.startswith("accel x:") for n in doc["excitation"])
    assert not any(n.startswith("accel y:") or n.startswith("accel z:") for n in doc["excitation"])
    # sensor x's share of gravity is -sin(tilt) cos(roll): tilts 0 and 45 at roll 0 and 90 span 0.71 of it
    # (poor), tilts -45..45 span 1.41
    half = Routine(steps=[GridStep(roll_deg=[0.0, 90.0], tilt_deg=[0.0, 45.0])])
    most = Routine(steps=[GridStep(roll_deg=[0.0, 90.0], tilt_deg=[-45.0, 0.0, 45.0])])
    assert any(n.startswith("accel x:")
               for n in routine_prediction(half, GIMBAL, SensorNoise(), None, None, 1)["excitation"])
    assert not any(n.startswith("accel x:")
                   for n in routine_prediction(most, GIMBAL, SensorNoise(), None, None, 1)["excitation"])


def test_parse_site() -> None:
    s = parse_site("51.48,-0.01,45,2026-06-01")
    assert (s.latitude_deg, s.longitude_deg, s.altitude_m, str(s.date)) == (51.48, -0.01, 45.0, "2026-06-01")
    assert parse_site("60").latitude_deg == 60.0
    from shared.errors import ConfigError

    for bad in ("", "95", "north", "1,2,3,4,5", "51,0,0,June"):
        with pytest.raises(ConfigError, match="--site"):
            parse_site(bad)


def test_cli_json_compare_and_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "short.toml"
    other.write_text("""
name = "short"
[[steps]]
kind = "poses"
poses_deg = [[0, 0, 90], [0, 0, -90], [0, 90, 0], [0, -90, 0], [0, 0, 0], [0, 180, 0]]
dwell_s = 2.0
[[steps]]
kind = "rotation"
axis = "x"
gimbal_axis = "roll"
start_deg = -90
end_deg = 90
still_as_static = true
[[steps]]
kind = "rotation"
axis = "z"
gimbal_axis = "pan"
start_deg = -90
end_deg = 90
""")
    assert main(["routine", "check", "--compare", str(other), "--json", "--product",
                 str(builtin_path("sim-imu")), "--site", "60,0,0,2026-06-01"]) == 0
    doc = json.loads(capsys.readouterr().out)
    for d in (doc, doc["compare"]):
        assert set(d["predicted_sd"]) == {"accel", "mag", "gyro"}
        assert all(len(d["predicted_sd"][k][p]) == 3 for k in d["predicted_sd"] for p in ("gain", "bias"))
        assert d["cycle_s"] > 0 and d["site"]["gravity_mps2"] == pytest.approx(9.8191, abs=1e-4)
    assert doc["routine"] == "madgwick-2010" and doc["compare"]["routine"] == "short"
    assert doc["compare"]["predicted_sd"]["gyro"]["gain"][1] is None  # no rotation about y
    assert doc["compare"]["poses"] == 6 and doc["compare"]["rotations"] == 2
    assert doc["compare"]["static_poses"] == 8  # the rotation's still windows too
    assert main(["routine", "check", "--compare", str(other)]) == 0
    text = capsys.readouterr().out
    assert "madgwick-2010" in text and "short" in text and "units per hour per gimbal" in text
    assert "poorly excited: step 2 rotation z (pan)" in text
    assert "refused: accel" in text  # 8 poses for the full model's 9 parameters


def test_cli_takes_slots_noise_site_and_product_from_the_station_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    station = tmp_path / "station.toml"
    station.write_text(f"""
station = "s1"
product_file = "{builtin_path('sim-imu').as_posix()}"
[[slots]]
slot = 0
port = "linecalsim://s1/imu0"
[[slots]]
slot = 1
port = "linecalsim://s1/imu1"
[site]
latitude_deg = 60.0
date = 2026-06-01
[noise]
accel_mps2 = 0.066
[simulator]
seed = 1
""")
    assert main(["routine", "check", "--config", str(station), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["slots"] == 2 and doc["units_per_hour"] == pytest.approx(7200 / doc["cycle_s"], rel=2e-3)
    assert doc["gravity_mps2"] == pytest.approx(9.8191, abs=1e-4) and doc["product"] == "sim-imu"
    site = Site(latitude_deg=60.0, date=dt.date(2026, 6, 1))
    plain = routine_prediction(default_routine(), GIMBAL, SensorNoise(), site, builtin_product("sim-imu"), 2)
    sd, plain_sd = doc["predicted_sd"], plain["predicted_sd"]
    assert sd["accel"]["bias"] == pytest.approx([2 * b for b in plain_sd["accel"]["bias"]], rel=1e-9)
    assert sd["mag"]["gain"] == pytest.approx(plain_sd["mag"]["gain"], rel=1e-9)


def test_the_gimbals_heading_turns_the_field_in_the_world_frame() -> None:
    day = dt.date(2026, 6, 1)
    declination = Site(latitude_deg=60.0, date=day).magnetic_field().declination_deg

    def mag_sd(heading: float | None) -> list[float]:
        site = Site(latitude_deg=60.0, date=day, heading_deg=heading)
        doc = routine_prediction(default_routine(), GIMBAL, SensorNoise(), site, None, 1)
        return doc["predicted_sd"]["mag"]["bias"]

    # x at pan 0 pointing to magnetic north is the default; a quarter turn away changes what the grid sees
    assert mag_sd(declination) == pytest.approx(mag_sd(None), rel=1e-9)
    assert mag_sd(declination + 90.0) != pytest.approx(mag_sd(None), rel=1e-3)


def test_settle_detection_waits_for_a_servo_behind_its_pulse_and_the_first_move_waits_the_ceiling() -> None:
    detect = SettleDetection(gyro_sd_max_dps=0.5, window_s=0.05)
    r = Routine(steps=[GridStep(roll_deg=[0.0, 180.0], tilt_deg=[0.0], dwell_s=1.0)], settle=detect)
    slow = ServoTiming(slew_dps={"roll": 100.0})  # the pulse ramps at 108.9 deg/s: the servo arrives later
    lag_s = 180 / 100.0 - 180 / ROLL_DPS  # 0.147 s: the fourth 0.05 s window is the first after it
    first = 0.01 + 0.3 + 1.0  # no move to the home pose, half a poll, the ceiling (no still reference yet)
    assert plan_routine(r, GIMBAL, slow).cycle_s == pytest.approx(
        first + 180 / ROLL_DPS + 0.01 + 4 * 0.05 + 1.0, rel=1e-9)
    assert lag_s == pytest.approx(0.147, abs=1e-3)
    assert plan_routine(r, GIMBAL).cycle_s == pytest.approx(first + 180 / ROLL_DPS + 0.01 + 0.05 + 1.0, rel=1e-9)


def test_every_parameter_with_a_ceiling_has_its_ratio_and_the_worst_is_the_largest() -> None:
    product = builtin_product("sim-imu")
    doc = routine_prediction(default_routine(), GIMBAL, SensorNoise(), None, product, 2)
    names = [r["parameter"] for r in doc["ratios"]]
    # the sim-imu ceilings: every gain (relative U) and the accelerometer's and magnetometer's biases
    assert len(names) == 15 and {"gyro.gain_z", "accel.bias_x", "mag.bias_z"} <= set(names)
    assert doc["worst"] == max(doc["ratios"], key=lambda r: r["ratio"])
    u = doc["predicted_u"]["mag"]["bias"][1]
    assert next(r for r in doc["ratios"] if r["parameter"] == "mag.bias_y")["ratio"] == pytest.approx(
        u / product.limits().mag.bias_sd_max)
