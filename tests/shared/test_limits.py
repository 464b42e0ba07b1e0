"""Product limits: every window and ceiling can fail, and a record without a product is never a PASS."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from shared.limits import Limits, SensorLimits, Window, rate
from shared.product import Product, builtin_names, builtin_product, parse_product
from shared.records import CalibrationRecord, FitQuality, LimitCheck, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind


def _cal(gain: float = 6.0e-4, gain_sd: float | None = 3.0e-7, bias_sd: float | None = 0.002,
         sensor: SensorKind = SensorKind.ACCEL) -> SensorCalibration:
    q = FitQuality(n_samples=45, rms=0.002, max_abs_residual=0.005, gain_std=[gain_sd] * 3, bias_std=[bias_sd] * 3,
                   solver_status="Solve_Succeeded", iterations=1, residual_unit="m/s^2")
    return SensorCalibration(sensor=sensor, model=GainModel.DIAGONAL, gain=[gain] * 3, bias=[0.1, 0.0, -0.1],
                             bias_raw=[0.0] * 3, output_unit="m/s^2", quality=q, verdict=Verdict.PASS)


PRODUCT = SensorLimits(gain_nominal=6.0e-4, gain_tolerance_rel=0.05, bias=Window(low=-0.5, high=0.5),
                       rms_max=0.01, max_abs_residual_max=0.03, gain_sd_max_rel=1e-3, bias_sd_max=0.01)


def _failed(cal: SensorCalibration) -> set[str]:
    return {c.name.rstrip("xyz").rstrip("_") for c in rate(cal, PRODUCT).checks if c.failed}


def test_a_good_unit_passes() -> None:
    assert rate(_cal(), PRODUCT).verdict is Verdict.PASS


@pytest.mark.parametrize(("factor", "fails"), [(2.0, True), (0.5, True), (1.04, False), (5.0, True)])
def test_gain_window_around_nominal(factor: float, fails: bool) -> None:
    assert ("gain" in _failed(_cal(gain=6.0e-4 * factor))) is fails


def test_sd_ceilings_fail_at_twice_the_limit_and_when_not_estimable() -> None:
    # the ceilings hold the expanded uncertainty U = 2u: u at the ceiling fails, u at half of it passes
    assert "gain_U" in _failed(_cal(gain_sd=6.0e-4 * 1e-3))
    assert "gain_U" not in _failed(_cal(gain_sd=0.5 * 6.0e-4 * 1e-3))
    assert "bias_U" in _failed(_cal(bias_sd=0.01))
    assert "bias_U" not in _failed(_cal(bias_sd=0.005))
    assert {"gain_U", "bias_U"} <= _failed(_cal(gain_sd=None, bias_sd=None))  # no evidence: not a PASS


def test_gyro_residual_is_no_check() -> None:
    names = {c.name for c in rate(_cal(sensor=SensorKind.GYRO), PRODUCT).checks}
    assert "rms" not in names and "max_abs_residual" not in names  # exactly determined: zero by construction


def test_gain_window_given_twice_is_refused() -> None:
    with pytest.raises(ValidationError, match="not both"):
        SensorLimits(gain_nominal=1.0, gain_tolerance_rel=0.1, gain=Window(low=0.5))
    with pytest.raises(ValidationError, match="go together"):
        SensorLimits(gain_nominal=1.0)


def test_verdict_without_product_is_unrated() -> None:
    cal = rate(_cal(), Limits().accel)
    assert CalibrationRecord.overall([cal, cal, cal], rated=False) is Verdict.UNRATED
    assert CalibrationRecord.overall([cal, cal, cal], rated=True) is Verdict.PASS
    failed_unit_check = [LimitCheck(name="pose_angle_max", value=90.0, high=2.5, passed=False)]
    assert CalibrationRecord.overall([cal, cal, cal], failed_unit_check, rated=False) is Verdict.FAIL
    not_done = [LimitCheck(name="sample_period", value=None, passed=None, detail="no marks")]
    assert CalibrationRecord.overall([cal, cal, cal], not_done) is Verdict.PASS


def test_shipped_products_load_and_have_stable_digests() -> None:
    assert {"sim-imu", "example-mpu9250"} <= set(builtin_names())
    for name in builtin_names():
        p = builtin_product(name)
        assert p.digest() == builtin_product(name).digest() and p.digest().startswith("sha256:")
        for kind in SensorKind:
            assert p.limits().sensor(kind).gain_window().low is not None
    sim = builtin_product("sim-imu")
    changed = Product.model_validate({**sim.model_dump(), "description": "other"})
    assert changed.digest() != sim.digest()


def test_product_names_are_plain() -> None:
    for bad in ("abc\n", "../x", "", "a b"):
        with pytest.raises(Exception, match="product file t"):
            parse_product(f"name = {bad!r}\n".replace("'", '"'), "t")
