"""The station's verification phase: the solver's fit written into each unit through the product's writer,
then the unit's calibrated output read at poses the fit did not use (``RunVerified``).

The agent runs its real drivers on the simulated gimbal; the recording link stands in for the bus and
the solver: its ``answer`` is the solver's report on the run. Written here are the simulator's true
parameters, so the unit's calibrated output must show the true fields.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import LinecalError
from shared.kinematics import mounting_matrix, sensor_to_world
from shared.product import builtin_path, load_product
from shared.records import Verdict
from shared.wire.messages import RunCompleted, SlotVerification
from shared.wire.results import RunReport, SensorParameters, UnitParameters, UnitReport
from stations.routine import DEFAULT_VERIFY_POSES_DEG, Routine, VerifyPhase
from stations.sim.truth import UnitTruth
from tests.stations.conftest import SimAgent, short_routine

RATE_HZ = 256.0
LSB = load_product(builtin_path("sim-imu")).writer.output_lsb  # type: ignore[union-attr]
UNITS = {"accel": "m/s^2", "mag": "field", "gyro": "deg/s"}


def _verifying(fit_wait_s: float = 30.0) -> Routine:
    return short_routine().model_copy(update={"verify": VerifyPhase(poses_deg=DEFAULT_VERIFY_POSES_DEG,
                                                                   fit_wait_s=fit_wait_s)})


def _parameters(truth: UnitTruth) -> UnitParameters:
    return UnitParameters(**{k: SensorParameters(gain=getattr(truth, k).gain, bias=getattr(truth, k).bias,
                                                 output_unit=u) for k, u in UNITS.items()})


def _fitted(sa: SimAgent, serials: dict[int, str], params: dict[int, UnitParameters | None]) -> Callable[[str], Any]:
    def answer(run_id: str) -> RunReport:
        return RunReport(station=sa.agent.config.station, run_id=run_id, status="fitted", units=[
            UnitReport(unit_serial=serials[slot], slot=slot, verdict=Verdict.PASS, parameters=params.get(slot))
            for slot in serials])
    return answer


def _calibrated(sv: SlotVerification, truth: UnitTruth) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per pose the dwell's accel, mag, gyro means in output units: the unit's own counts times the lsb, or
    (raw) the true calibration applied on the line."""
    out = []
    for p in sv.poses:
        m = np.asarray(p.dwell.mean)
        if sv.output == "unit":
            out.append((m[0:3] * LSB.accel, m[6:9] * LSB.mag, m[3:6] * LSB.gyro))
        else:
            a, g, b = (getattr(truth, k) for k in ("accel", "gyro", "mag"))
            out.append((np.asarray(a.K) @ m[0:3] - a.bias, np.asarray(b.K) @ m[6:9] - b.bias,
                        np.asarray(g.K) @ m[3:6] - g.bias))
    return out


def test_the_fit_is_written_into_each_unit_and_read_back_at_the_verification_poses(
        sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(), product_file=builtin_path("sim-imu"))
    serials = {0: "V-0", 1: "V-1"}
    sa.link.answer = _fitted(sa, serials, {s: _parameters(sa.world.truth[s]) for s in serials})
    blocks_before = {s: len(b) for s, b in sa.link.blocks.items()}
    outcome = sa.agent.run(serials)
    assert outcome.completed, outcome.reason
    (done,) = [e for e in sa.link.events if isinstance(e, RunCompleted)]
    # the verification's samples are not the run's data: no block follows the RunCompleted
    assert {s: len(b) - blocks_before.get(s, 0) for s, b in sa.link.blocks.items()} == done.blocks
    (verified,) = sa.link.verified()
    assert verified.run_id == outcome.run_id and not verified.reason
    # the station keeps the run for a solver until the verification, not only until the fit's data
    ends = {type(e).__name__: end for e, end in zip(sa.link.events, sa.link.ends_run, strict=True)}
    assert ends["RunCompleted"] is False
    assert [sv.slot for sv in verified.slots] == [0, 1]  # slot 0 streams lines, slot 1 frames
    for sv in verified.slots:
        assert sv.output == "unit" and sv.writer == "stations.sim.unit_writer:write_calibration"
        assert not sv.reason and not sv.skipped and len(sv.poses) == 4
        for i, (a, m, g) in enumerate(_calibrated(sv, sa.world.truth[sv.slot])):
            assert abs(np.linalg.norm(a) / 9.81 - 1) < 3e-3, (sv.slot, i, a)  # the unit reads the true fields
            assert abs(np.linalg.norm(m) - 1) < 5e-3, (sv.slot, i, m)
            assert float(np.abs(g).max()) < 1.0  # at rest (the bias written is the one at the run's start)
        turns = [float(np.linalg.norm(np.asarray(p.move.mean[3:6]) * LSB.gyro * p.move.count / RATE_HZ))
                 for p in sv.poses[1:] if p.move is not None]
        np.testing.assert_allclose(turns, [90.0, 80.0, 90.0], atol=1.0)  # roll, tilt, pan: one axis each
        # gravity at each pose points where its angles say, for the way the unit really sits in its slot
        M = mounting_matrix(*sa.world.truth[sv.slot].mounting_error_deg)
        for p, (a, _, _) in zip(sv.poses, _calibrated(sv, sa.world.truth[sv.slot]), strict=True):
            up = sensor_to_world(p.pose.pan_deg, p.pose.roll_deg, p.pose.tilt_deg, M).T @ np.array([0.0, 0, 1])
            assert math.degrees(math.acos(min(1.0, float(a @ up) / float(np.linalg.norm(a))))) < 0.5


def test_without_a_writer_the_raw_counts_are_read_for_the_line_to_apply(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying())  # no product, so no writer
    serials = {0: "R-0", 1: "R-1"}
    sa.link.answer = _fitted(sa, serials, {s: _parameters(sa.world.truth[s]) for s in serials})
    assert sa.agent.run(serials).completed
    (verified,) = sa.link.verified()
    for sv in verified.slots:
        assert sv.output == "raw" and sv.writer == "" and len(sv.poses) == 4
        raw_accel = np.asarray(sv.poses[0].dwell.mean[0:3])
        assert np.linalg.norm(raw_accel) > 10_000  # counts, not m/s^2 (about 16,384 per g)
        for a, m, _ in _calibrated(sv, sa.world.truth[sv.slot]):
            assert abs(np.linalg.norm(a) / 9.81 - 1) < 3e-3 and abs(np.linalg.norm(m) - 1) < 5e-3


def test_a_unit_without_parameters_is_skipped_and_a_refused_write_is_said(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(), product_file=builtin_path("sim-imu"))
    serials = {0: "S-0", 1: "S-1"}
    bad = _parameters(sa.world.truth[0])
    bad = bad.model_copy(update={"gyro": bad.gyro.model_copy(update={"bias": [math.nan, 0.0, 0.0]})})
    sa.link.answer = _fitted(sa, serials, {0: bad})  # slot 1's fit did not pass: no parameters
    assert sa.agent.run(serials).completed
    (verified,) = sa.link.verified()
    by_slot = {sv.slot: sv for sv in verified.slots}
    assert by_slot[1].skipped and by_slot[1].poses == [] and "not written" in by_slot[1].reason
    assert not by_slot[0].skipped and by_slot[0].poses == []
    assert "S-0" in by_slot[0].reason and "fail" in by_slot[0].reason, by_slot[0].reason


def test_no_fit_in_time_ends_the_phase_saying_so(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(fit_wait_s=0.5), product_file=builtin_path("sim-imu"))
    sa.link.answer = lambda run_id: None  # the solver never answers
    outcome = sa.agent.run({0: "N-0", 1: "N-1"})
    assert outcome.completed  # the fit's data are complete: the run is not aborted
    (verified,) = sa.link.verified()
    assert "no fit of run" in verified.reason and "within 0.5 s" in verified.reason
    assert all(sv.poses == [] for sv in verified.slots)


def test_a_run_the_solver_failed_is_not_verified(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(), product_file=builtin_path("sim-imu"))  # the default answer: run failed
    assert sa.agent.run({0: "F-0", 1: "F-1"}).completed
    assert sa.link.verified() == []


def test_an_abort_during_the_verification_keeps_what_was_measured_and_says_why(
        sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(), product_file=builtin_path("sim-imu"))
    serials = {0: "A-0", 1: "A-1"}
    sa.link.answer = _fitted(sa, serials, {s: _parameters(sa.world.truth[s]) for s in serials})
    real_move = sa.agent.motion.move
    verify_moves = 0

    def move(pose: Any, phase: str, settle_by_gyro: bool = True) -> Any:
        nonlocal verify_moves
        if phase == "verify":
            verify_moves += 1
            if verify_moves == 3:
                sa.agent.abort("operator pressed Abort")
        return real_move(pose, phase, settle_by_gyro)

    sa.agent.motion.move = move  # type: ignore[method-assign]
    assert sa.agent.run(serials).completed
    (verified,) = sa.link.verified()
    assert "operator pressed Abort" in verified.reason
    assert all(len(sv.poses) == 2 for sv in verified.slots)


def test_a_unit_tested_again_is_put_back_to_raw_output_before_its_fit(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying(), product_file=builtin_path("sim-imu"))
    serials = {0: "T-0", 1: "T-1"}
    sa.link.answer = _fitted(sa, serials, {s: _parameters(sa.world.truth[s]) for s in serials})
    assert sa.agent.run(serials).completed  # written: the units now stream calibrated counts
    assert all(sv.output == "unit" and len(sv.poses) == 4 for sv in sa.link.verified()[0].slots)
    sa.link.blocks.clear()
    sa.link.answer = lambda run_id: RunReport(station="?", run_id=run_id, status="failed", reason="test")
    assert sa.agent.run(serials).completed  # the same units again, as after a FAIL
    for slot in serials:
        _, data = sa.link.raw(slot)
        accel = np.linalg.norm(data[:, 0:3].astype(float), axis=1)
        # raw counts (about 16,384 per g) from the first published sample, not 1e-3 m/s^2 counts (9,810)
        assert accel.min() > 14_000, (slot, accel.min())


def test_an_entry_point_that_hangs_does_not_hang_the_run(sim_agent: Callable[..., SimAgent], tmp_path: Path,
                                                        monkeypatch: Any) -> None:
    import sys
    import threading

    release = threading.Event()
    module = tmp_path / "hanging_writer.py"
    module.write_text("def write(port, serial, parameters, timeout_s):\n    HANG.wait()\n    return 'late'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import hanging_writer  # type: ignore[import-not-found]

    hanging_writer.HANG = release
    product = load_product(builtin_path("sim-imu"))
    assert product.writer is not None
    hanging = product.model_copy(update={"writer": product.writer.model_copy(update={
        "entry_point": "hanging_writer:write", "raw_entry_point": None, "timeout_s": 0.2})})
    sa = sim_agent(_verifying())
    sa.agent.product = hanging
    serials = {0: "H-0", 1: "H-1"}
    sa.link.answer = _fitted(sa, serials, {s: _parameters(sa.world.truth[s]) for s in serials})
    try:
        assert sa.agent.run(serials).completed
    finally:
        release.set()
        sys.modules.pop("hanging_writer", None)
    (verified,) = sa.link.verified()
    for sv in verified.slots:
        assert sv.poses == [] and "did not return within 2.2 s" in sv.reason, sv.reason


def test_a_port_released_for_a_writer_command_is_opened_again_and_streams(sim_agent: Callable[..., SimAgent]) -> None:
    sa = sim_agent(_verifying())
    reader = sa.agent.readers[0]
    assert reader.wait_first_sample(5.0)
    before = reader.source
    with sa.agent.verification.released(0):
        assert reader._released  # the reader leaves the closed port alone while the command runs
    assert reader.source is not before and reader.seen_sample and reader.error is None
    # a port that cannot be opened again is a failed device, said as such (the supervision takes it up)
    sa.agent.devices.reopen_imu = lambda cfg: (_ for _ in ()).throw(OSError(2, "No such file or directory"))  # type: ignore[method-assign]
    try:
        with sa.agent.verification.released(0):
            pass
    except LinecalError as exc:
        assert "could not open the port again after the calibration writer" in str(exc)
    else:
        raise AssertionError("a port that does not open again must fail")
    assert reader.error is not None and "could not open the port again" in reader.error
