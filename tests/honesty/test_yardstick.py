"""The honesty suite's yardstick itself, on made-up records and a quiet simulated unit (fast: part of
``make test``): the gyro bias's truth is what the simulated unit puts out, the vector error and the
per-class figures are what their definitions say, the mutants read the budget by name, and a block
cannot be made kinder than the simulator's defaults."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from shared.records import BudgetTerm, CalibrationRecord, FitQuality, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind
from stations.sim.physics import PotCurve
from stations.sim.truth import Environment, UnitSpread, UnitTruth
from stations.sim.world import SimConfig
from tests.honesty.metrics import (
    NoBudgetError,
    all_stats,
    biggest_term,
    directions,
    halved,
    stated,
    vector_error,
    without_term,
)
from tests.honesty.world import DEMO, RIG, Block, StillWindow, UnitSample, gyro_bias_measurand, not_kinder
from tests.stations.test_sim_physics import quiet_unit, world

GYRO_LSB = 1e-4  # deg/s per count: the quiet unit's gyro resolves its bias far below the drift


def test_the_gyro_bias_truth_is_what_the_simulated_unit_reads_at_rest() -> None:
    truth = quiet_unit(gyro_gain=GYRO_LSB, gyro_drift_dps_per_s=[0.004, -0.003, 0.002],
                       gyro_warmup_dps=[0.3, -0.2, 0.1], gyro_warmup_tau_s=20.0, rate_error_ppm=2000.0)
    w, _, clock = world(units={0: truth}, pot_nonlinearity_deg=0.0)
    clock.sleep(7.3)
    w.new_units(run=1)  # the second batch: its sequence numbers go on from the first's
    imu = w.imus[0]
    assert imu.first_seq > 0
    seqs, rows = [], []
    for _ in range(8):
        clock.sleep(5.0)
        s, d = imu.read_samples()
        seqs.append(s)
        rows.append(d)
    seq, raw = np.concatenate(seqs), np.concatenate(rows)
    rate = w.imus[0].true_rate_hz
    read = raw[:, 3:6] @ truth.gyro.K.T  # at rest c = 0: K u is the bias itself
    t = (seq - imu.first_seq) / rate
    assert np.max(np.abs(read - truth.gyro_bias_dps(t))) <= GYRO_LSB  # within the count's rounding
    # windows as a station's segments name them: the measurand is the windows' mean of the bias
    windows = [StillWindow("x", "still_before", int(seq[100]), int(seq[612])),
               StillWindow("x", "still_after", int(seq[5000]), int(seq[5512]))]
    measured = np.mean([read[100:612].mean(axis=0), read[5000:5512].mean(axis=0)], axis=0)
    got = gyro_bias_measurand(truth, imu.first_seq, rate, windows)
    np.testing.assert_allclose(got, measured, atol=GYRO_LSB / 10)
    # timed from the first batch's start instead of this unit's own, the windows are 7.3 s late: visibly off
    wrong = gyro_bias_measurand(truth, 0, rate, windows)
    assert np.max(np.abs(wrong - measured)) > 100 * GYRO_LSB


def test_the_vector_error_is_zero_for_the_truth_and_the_left_out_terms_for_a_diagonal_fit() -> None:
    g = 9.81 / 16384
    K = g * np.array([[1.01, 0.002, -0.001], [0.002, 0.99, 0.0015], [-0.001, 0.0015, 1.0]])
    b = np.array([0.2, -0.1, 0.3])
    dirs = directions()
    assert vector_error(K, b, K, b, 9.81, dirs) < 1e-12
    D = np.diag(np.diag(K))
    worst = float(np.linalg.norm(D @ np.linalg.inv(K) - np.eye(3), 2))  # the largest error over every d, no bias
    got = vector_error(K, np.zeros(3), D, np.zeros(3), 9.81, dirs)
    assert 0.98 * worst <= got <= worst * (1 + 1e-9)


def _cal(kind: SensorKind, gain: list[float], gain_sd: list[float | None], bias: list[float],
         bias_sd: list[float | None], budget: list[BudgetTerm]) -> SensorCalibration:
    q = FitQuality(n_samples=45, rms=0.0, max_abs_residual=0.0, gain_std=gain_sd, bias_std=bias_sd,
                   solver_status="Solve_Succeeded", iterations=1, residual_unit="", uncertainty_budget=budget)
    return SensorCalibration(sensor=kind, model=GainModel.DIAGONAL, gain=gain, bias=bias, bias_raw=[0.0] * 3,  # type: ignore[arg-type]
                             output_unit="", quality=q, verdict=Verdict.PASS)


def _unit(serial: str, z: float, with_budget: bool = True) -> UnitSample:
    """A unit whose every parameter is off by ``z`` times its stated u; u from a ``noise`` term (0.6 of
    the variance) and an ``angle`` term (0.4)."""
    truth = quiet_unit()
    cals = {}
    for kind, s in ((SensorKind.ACCEL, truth.accel), (SensorKind.MAG, truth.mag), (SensorKind.GYRO, truth.gyro)):
        k, b = np.diag(s.K), s.b
        gu, bu = 1e-4 * k, np.full(3, 1e-3)
        budget = [BudgetTerm(name="noise", gain=list(np.sqrt(0.6) * gu), bias=list(np.sqrt(0.6) * bu)),
                  BudgetTerm(name="angle", gain=list(np.sqrt(0.4) * gu), bias=list(np.sqrt(0.4) * bu))]
        cals[kind.value] = _cal(kind, list(k + z * gu), list(gu), list(b + z * bu), list(bu),
                                budget if with_budget else [])
    windows = (StillWindow("x", "still_before", 0, 256),)
    gyro_b = gyro_bias_measurand(truth, 0, 256.0, windows)
    cals["gyro"] = cals["gyro"].model_copy(update={"bias": list(gyro_b + z * 1e-3)})
    record = CalibrationRecord(
        unit_serial=serial, station="g1", line="l", run_id="r", slot=0, started_at="", ended_at="",
        routine_name="", routine_hash="", software_version="", solver_version="", accel=cals["accel"],
        mag=cals["mag"], gyro=cals["gyro"], verdict=Verdict.PASS)
    return UnitSample(block="made-up", serial=serial, station="g1", slot=0, record=record, record_dir=Path("."),
                      truth=truth, environment=Environment(), first_seq=0, true_rate_hz=256.0,
                      still_windows=windows)


def test_the_class_figures_and_the_mutants_read_the_budget_by_name() -> None:
    zs = np.random.default_rng(3).standard_normal(400)
    units = [_unit(f"u{i}", float(z)) for i, z in enumerate(zs)]
    rows = all_stats(units)
    assert list(rows) == ["accel gain", "accel bias", "mag gain", "mag bias", "gyro gain", "gyro bias"]
    expect_within = float(np.mean(np.abs(zs) <= 2))
    for row in rows.values():
        assert row.n == 3 * len(zs) and row.no_u == 0 and row.missing == 0
        assert row.within_2u == pytest.approx(expect_within)
        assert row.sd_z == pytest.approx(np.std(np.repeat(zs, 3), ddof=1), rel=1e-6)
        assert not row.failures()
    for row in all_stats(units, halved).values():
        assert row.sd_z == pytest.approx(2 * np.std(np.repeat(zs, 3), ddof=1), rel=1e-6)
        assert row.failures()
    assert biggest_term(units, "accel gain") == "noise"
    assert biggest_term(units, "gyro bias") == "noise"
    cal = units[0].record.accel
    assert isinstance(cal, SensorCalibration)
    g, b = without_term("noise")(cal)
    np.testing.assert_allclose(g, np.sqrt(0.4) * stated(cal)[0], rtol=1e-9)
    np.testing.assert_allclose(b, np.sqrt(0.4) * stated(cal)[1], rtol=1e-9)
    np.testing.assert_allclose(without_term("no such term")(cal)[0], stated(cal)[0])
    for row in all_stats(units, without_term("noise")).values():
        assert row.sd_z == pytest.approx(np.std(np.repeat(zs, 3), ddof=1) / math.sqrt(0.4), rel=1e-6)
        assert row.failures()


def test_a_record_without_a_budget_says_so() -> None:
    units = [_unit("u0", 0.5, with_budget=False)]
    cal = units[0].record.mag
    assert isinstance(cal, SensorCalibration)
    with pytest.raises(NoBudgetError, match="no uncertainty budget"):
        without_term("noise")(cal)
    with pytest.raises(NoBudgetError, match="no uncertainty budget"):
        biggest_term(units, "mag bias")


def test_a_parameter_without_u_is_never_within_2u() -> None:
    unit = _unit("u0", 0.1)
    gyro = unit.record.gyro
    assert isinstance(gyro, SensorCalibration)
    q = gyro.quality.model_copy(update={"bias_std": [None, None, None]})
    record = unit.record.model_copy(update={"gyro": gyro.model_copy(update={"quality": q})})
    row = all_stats([UnitSample(**{**unit.__dict__, "record": record})])["gyro bias"]
    assert row.no_u == 3 and row.within_2u == 0.0
    assert any("state no u" in f for f in row.failures())


def test_no_block_is_kinder_than_the_simulators_defaults() -> None:
    for block in (DEMO, RIG):
        for i in range(block.stations):
            not_kinder(block.simulator(i))
    with pytest.raises(ValueError, match="kinder"):
        Block("soft", seed=1, pot_nonlinearity_deg=0.1)
    with pytest.raises(ValueError, match="kinder than its defaults in cross_axis"):
        not_kinder(SimConfig(pot_nonlinearity_deg=0.2, spread=UnitSpread(cross_axis=0.0)))
    with pytest.raises(ValueError, match="pot_nonlinearity_deg"):
        not_kinder(SimConfig(pot_nonlinearity_deg=0.0))


def test_the_rigs_rotations_miss_by_0_3_deg_with_both_signs() -> None:
    misses = []
    for i in range(RIG.stations):
        for axis, curve in RIG.pot_curves(i).items():
            assert max(abs(curve(a)) for a in range(-180, 181)) <= 0.2 + 1e-9, axis  # no worse than the sample's
            misses.append(curve(90.0) - curve(-90.0))  # the routine turns each axis from -90 to 90 deg
    np.testing.assert_allclose(np.abs(misses), 0.3, atol=1e-12)
    assert min(misses) < 0 < max(misses)


def test_unit_truth_round_trips_with_its_drift() -> None:
    truth = UnitTruth.model_validate(quiet_unit(gyro_drift_dps_per_s=[0.001, 0.0, 0.0]).model_dump(mode="json"))
    np.testing.assert_allclose(truth.gyro_bias_dps([0.0, 10.0])[:, 0], [1.5, 1.51])


def test_set_pot_curves_replace_the_random_ones_and_leave_the_other_axes_alone() -> None:
    curve = PotCurve(0.15, 0.0, 0.05, math.pi / 2)
    random_w, _, _ = world(seed=5, pot_nonlinearity_deg=0.2)
    set_w, _, _ = world(seed=5, pot_nonlinearity_deg=0.2, pot_curves={"roll": curve})
    assert set_w.physics.joint_deg("roll") == pytest.approx(curve(0.0))  # home: 0 deg commanded
    assert set_w.physics.joint_deg("roll") != pytest.approx(random_w.physics.joint_deg("roll"))
    for axis in ("pan", "tilt"):
        assert set_w.physics.joint_deg(axis) == random_w.physics.joint_deg(axis)
