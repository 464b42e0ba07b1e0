"""``linecal routine design``: the designed routine holds every ceiling with the margin, is no longer than it
must be (halving any dwell or still window it lengthened breaks a ceiling), excites every axis, verifies on
every gimbal axis at poses the fit does not use, and the shipped ``deploy/routine-30s.toml`` is its design."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from linecal.cli import main
from linecal.design_model import Design, DesignInputs, DesignOptions
from linecal.routine_check import routine_prediction, servo_timing
from linecal.routine_design import design_routine
from shared.product import load_product
from stations.config import load_station
from stations.routine import PosesStep, RotationStep, Routine, load_routine, plan_routine, pose_rotation_deg

#: Routines designed from scratch (a search over hundreds of poses): in `make test-statistics`, not in `make test`
#: or the quick tier.
pytestmark = pytest.mark.statistics

ROOT = Path(__file__).resolve().parents[2]
STATION = ROOT / "deploy" / "station-sim.toml"
PRODUCT = ROOT / "shared" / "products" / "sim-imu.toml"
#: Tight enough that the gyro's still windows must grow beyond their floors: the design's times are tested.
MARGIN = 0.3
#: A narrower search than the command's (fewer chains and structures): the same method, quicker.
QUICK = {"chains": 8, "structures": 2}


def _inputs() -> DesignInputs:
    cfg = load_station(STATION)
    return DesignInputs(cfg.gimbal, cfg.noise, cfg.site, load_product(PRODUCT), len(cfg.slots), servo_timing(cfg))


def _predict(routine: Routine) -> dict[str, object]:
    i = _inputs()
    return routine_prediction(routine, i.gimbal, i.noise, i.site, i.product, i.slots, i.servos)


@pytest.fixture(scope="module")
def design() -> Design:
    return design_routine(_inputs(), DesignOptions(margin=MARGIN, **QUICK))  # type: ignore[arg-type]


def test_every_parameter_within_the_margin_and_every_axis_excited(design: Design) -> None:
    doc = design.prediction
    assert doc["problems"] == [] and doc["refused"] == {} and doc["excitation"] == []
    assert all(r["ratio"] is not None and r["ratio"] <= MARGIN / 2 + 1e-9 for r in doc["ratios"]), doc["ratios"]
    assert doc["worst"]["ratio"] == pytest.approx(MARGIN / 2, rel=0.1)  # and it uses the margin, not more
    assert doc["static_poses"] >= 9 + DesignOptions().min_dof  # the full model's 9 and its residual freedom
    assert sorted(s.axis for s in design.routine.steps if isinstance(s, RotationStep)) == ["x", "y", "z"]


def test_halving_any_time_it_lengthened_breaks_a_ceiling(design: Design) -> None:
    o = design.options
    r = design.routine
    halved: list[Routine] = []
    for i, step in enumerate(r.steps):
        if isinstance(step, RotationStep) and step.still_s > o.min_still_s:
            halved.append(r.model_copy(update={"steps": [
                s.model_copy(update={"still_s": s.still_s / 2}) if k == i else s for k, s in enumerate(r.steps)]}))
    if any(isinstance(s, PosesStep) and s.dwell_s > o.min_dwell_s for s in r.steps):
        halved.append(r.model_copy(update={"steps": [
            s.model_copy(update={"dwell_s": s.dwell_s / 2}) if isinstance(s, PosesStep) else s for s in r.steps]}))
    assert halved, "the margin binds nothing: the test would not see a dwell longer than it must be"
    for short in halved:
        assert _predict(short)["worst"]["ratio"] > MARGIN / 2  # type: ignore[index]


def test_a_looser_margin_is_a_shorter_cycle_within_its_own_ceilings(design: Design) -> None:
    loose = design_routine(_inputs(), DesignOptions(margin=0.8, **QUICK))  # type: ignore[arg-type]
    assert loose.prediction["worst"]["ratio"] <= 0.4
    assert loose.prediction["cycle_s"] < design.prediction["cycle_s"]


def test_the_cycle_is_its_parts_and_the_plans(design: Design) -> None:
    i = _inputs()
    plan = plan_routine(design.routine, i.gimbal, i.servos)
    assert sum(design.breakdown.values()) == pytest.approx(plan.cycle_s, rel=1e-9)
    assert design.prediction["cycle_s"] == round(plan.cycle_s, 1)
    assert any(b.startswith("binding parameter: gyro.gain_") for b in design.bounds)
    assert any(b.startswith("longest move: rotation") for b in design.bounds)


def test_the_verification_turns_each_gimbal_axis_once_clear_of_the_fit(design: Design) -> None:
    v = design.routine.verify
    assert v is not None and len(v.poses_deg) == 4
    moved = [next(k for k in range(3) if a[k] != b[k]) for a, b in itertools.pairwise(v.poses_deg)]
    assert sorted(moved) == [0, 1, 2]
    fit = [p for s in design.routine.steps for p in
           ((s.start_pose(), s.end_pose()) if isinstance(s, RotationStep) else s.poses())]  # type: ignore[union-attr]
    assert min(pose_rotation_deg(q, p) for q in v.poses() for p in fit) >= design.options.verify_separation_deg


def test_the_command_writes_the_shipped_routine(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.toml"
    code = main(["routine", "design", "--config", str(STATION), "--product", str(PRODUCT), "--margin", "0.35",
                 "--name", "line-30s", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "binding parameter: gyro.gain_" in text and "longest move:" in text
    assert load_routine(out).digest() == load_routine(ROOT / "deploy" / "routine-30s.toml").digest()


def test_a_margin_no_design_meets_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["routine", "design", "--config", str(STATION), "--margin", "0"])
    assert code == 2 and "margin" in capsys.readouterr().err
