"""A run whose routine ends with a verification phase, through the real solver and results services on a
router: the fitted report carries the parameters and nothing is filed before the station's RunVerified;
with it the records carry the verification and its checks; a wrong verification fails the unit, and one
that never comes files the units as not verified."""

from __future__ import annotations

import dataclasses
import json
import queue
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.calibration.crosscheck import predicted_gravity
from services.results.service import ResultsConfig, ResultsService
from services.solver.assembler import RunAssembler, RunReady
from services.solver.fitting import BatchFitter, FitSettings
from services.solver.service import SolverConfig, SolverService
from services.solver.verification_hold import Listed
from shared.kinematics import mounting_matrix, sensor_to_world
from shared.records import CalibrationRecord, Verdict, load_record
from shared.sensor_model import SensorKind
from shared.unit_dataset import GyroDataset, UnitDataset
from shared.wire.keys import LineKeys
from shared.wire.messages import RunCompleted, RunStarted, RunVerified, SlotInfo, SlotVerification, VerifyMean
from shared.wire.results import RetainedRun, RunReport
from stations.link import StationLink
from stations.routine import DEFAULT_VERIFY_POSES_DEG
from tests.line.helpers import matched_publisher
from tests.services.calibration.test_verification import FIELD, LSB, RATE_HZ, TRUE_B, TRUE_K, _slot

LINE = "v"
KEYS = LineKeys(LINE)
STATION = "g1"
ROTATION_SAMPLES = 512


def _dataset(rng: np.random.Generator, serial: str, slot: int) -> UnitDataset:
    """The fit's data made through the true calibration, so that it fits back to it."""
    poses = np.array([(0.0, r, t) for r in range(-180, 181, 45) for t in range(-90, 91, 45)], dtype=float)
    up = predicted_gravity(poses, mounting_matrix(0, 0, 0))
    fields = np.array([sensor_to_world(*p, np.eye(3)).T @ FIELD for p in poses])

    def raw(name: str, c: np.ndarray) -> np.ndarray:
        return np.asarray(np.linalg.solve(TRUE_K[name], (c + TRUE_B[name]).T).T, dtype=float)

    accel = raw("accel", 9.81 * up) + rng.normal(scale=1.0, size=up.shape)
    mag = raw("mag", fields) + rng.normal(scale=0.5, size=up.shape)
    gyro = {}
    for axis in range(3):
        rate = np.zeros((ROTATION_SAMPLES, 3))
        rate[:, axis] = 180.0 * RATE_HZ / ROTATION_SAMPLES
        still = raw("gyro", np.zeros((1, 3)))
        turning = raw("gyro", rate) + rng.normal(scale=2.0, size=rate.shape)
        gyro[axis] = GyroDataset(axis=axis, raw=np.vstack([still, turning, still]), angle_deg=180.0,
                                 period_s=1 / RATE_HZ, noise_sd=np.full(3, 2.0))
    return UnitDataset(unit_serial=serial, slot=slot, poses_deg=poses, accel=accel, mag=mag, gyro=gyro,
                       rate_hz=RATE_HZ, ranges={k: None for k in SensorKind})


def _run(run_id: str, verify: bool = True, units: int = 2, product: dict[str, object] | None = None) -> RunReady:
    routine: dict[str, object] = {"steps": [], "verify": {"poses_deg": DEFAULT_VERIFY_POSES_DEG} if verify else None}
    serials = [f"V{i}" for i in range(units)]
    started = RunStarted(station=STATION, line=LINE, run_id=run_id, started_at="t0", routine_name="r",
                         routine_hash="sha256:0", routine=routine, software_version="0",
                         slots=[SlotInfo(slot=i, unit_serial=s, rate_hz=RATE_HZ) for i, s in enumerate(serials)],
                         segments_expected=0, product=product)
    rng = np.random.default_rng(7)
    return RunReady(started, RunCompleted(run_id=run_id, ended_at="t1", segments=0, blocks={}),
                    [_dataset(rng, s, i) for i, s in enumerate(serials)], 0.0)


def _verified(run_id: str, slots: list[SlotVerification]) -> RunVerified:
    return RunVerified(run_id=run_id, ended_at="t2", slots=slots)


def _slots(units: int = 2, output: str = "raw") -> list[SlotVerification]:
    return [_slot(output).model_copy(update={"slot": i, "unit_serial": f"V{i}"}) for i in range(units)]


@dataclass
class Line:
    solver: SolverService
    reports: queue.Queue[RunReport]
    out: Path
    station: zenoh.Session

    def report(self, run_id: str, status: str, timeout_s: float = 60.0) -> RunReport:
        while True:
            r = self.reports.get(timeout=timeout_s)
            if r.run_id == run_id and r.status == status:
                return r

    def publish(self, event: RunVerified) -> None:
        matched_publisher(self.station, KEYS.station(STATION, "events")).put(event.model_dump_json().encode())

    def record(self, serial: str) -> CalibrationRecord:
        [path] = self.out.glob(f"{serial}/*/calibration.json")
        return load_record(path.read_text())


@pytest.fixture
def line(client: Callable[[], zenoh.Session], tmp_path: Path, request: pytest.FixtureRequest,
         fitter_for: Callable[[FitSettings], BatchFitter]) -> Iterator[Line]:
    settings = {"verify_timeout_s": 600.0, **getattr(request, "param", {})}  # a test's own solver settings
    results = ResultsService(client(), ResultsConfig(line=LINE, out=tmp_path / "out", plots=False))
    solver = SolverService(client(), SolverConfig(line=LINE, warm_poses=45, batch_window_s=0.0,
                                                  **settings), fitter_for(FitSettings()))
    reports: queue.Queue[RunReport] = queue.Queue()
    watcher = client()
    sub = watcher.declare_subscriber(KEYS.solver_reports,
                                     lambda s: reports.put(RunReport.model_validate_json(s.payload.to_bytes())))
    try:
        yield Line(solver, reports, tmp_path / "out", client())
    finally:
        sub.undeclare()
        solver.close()
        results.close()


def test_the_fitted_report_has_the_parameters_and_the_records_wait_for_the_verification(line: Line) -> None:
    line.solver._on_outcome(_run("r1"))
    fitted = line.report("r1", "fitted")
    assert [u.verdict for u in fitted.units] == [Verdict.UNRATED] * 2
    for u in fitted.units:
        assert u.parameters is not None
        K = np.array(u.parameters.accel.gain)
        # the full model: its off-diagonal terms carry their noise
        assert K.shape == (3, 3) and np.allclose(K, TRUE_K["accel"], rtol=2e-3, atol=2e-7)
        assert np.allclose(u.parameters.gyro.bias, TRUE_B["gyro"], atol=0.02)
        assert u.parameters.mag.output_unit and u.parameters.gyro.output_unit == "deg/s"
    status = line.solver.status()
    assert status["runs_verifying"] == ["r1"] and status["runs_waiting_for_acks"] == []
    assert line.solver.delivery.counters["sent"] == 0 and line.solver.delivery.pending == 0
    assert not list(line.out.glob("V0/*"))

    line.publish(_verified("r1", _slots()))
    final = line.report("r1", "filed")
    assert [(u.verdict, u.failed_checks) for u in final.units] == [(Verdict.UNRATED, [])] * 2
    record = line.record("V0")
    assert record.verification is not None and len(record.verification.poses) == 4
    verify = {c.name: c for c in record.checks if c.name.startswith("verify_")}
    assert len(verify) == 6 and all(c.passed for c in verify.values())
    assert verify["verify_accel_magnitude"].value < 2e-3
    csv = next(line.out.glob("V0/*/verification.csv")).read_text().splitlines()
    assert len(csv) == 5 and csv[0].startswith("pan_deg,")
    status = line.solver.status()
    assert status["runs_verifying"] == [] and status["runs_verified"] == 1


def test_a_corrupted_verification_fails_the_unit_in_the_final_report(line: Line) -> None:
    line.solver._on_outcome(_run("r2"))
    line.report("r2", "fitted")
    slots = _slots()
    bad = slots[1]
    doubled = [p.model_copy(update={"dwell": VerifyMean(count=p.dwell.count, mean=[2 * v for v in p.dwell.mean[:3]]
                                                        + p.dwell.mean[3:], sd=p.dwell.sd)}) for p in bad.poses]
    line.publish(_verified("r2", [slots[0], bad.model_copy(update={"poses": doubled})]))
    final = line.report("r2", "filed")
    by = {u.unit_serial: u for u in final.units}
    assert by["V0"].verdict is Verdict.UNRATED
    assert by["V1"].verdict is Verdict.FAIL and "unit.verify_accel_magnitude" in by["V1"].failed_checks
    assert line.record("V1").verdict is Verdict.FAIL


def test_a_unit_read_after_its_write_is_scaled_by_the_products_lsb(line: Line) -> None:
    product = {"name": "imu-a", "writer": {"entry_point": "tests.writer:write", "output_lsb": LSB.model_dump()}}
    line.solver._on_outcome(_run("r5", product=product, units=1))
    assert line.report("r5", "fitted").units[0].verdict is Verdict.PASS
    line.publish(_verified("r5", _slots(1, "unit")))
    assert [u.verdict for u in line.report("r5", "filed").units] == [Verdict.PASS]
    record = line.record("V0")
    assert record.verification is not None and record.verification.output == "unit"
    assert record.verification.writer == "tests:write"
    assert all(c.passed for c in record.checks if c.name.startswith("verify_"))
    # the same counts read as raw ones fail (the station said what they are)
    line.solver._on_outcome(_run("r6", product=product, units=1))
    line.report("r6", "fitted")
    mixed = [s.model_copy(update={"output": "raw"}) for s in _slots(1, "unit")]
    line.publish(_verified("r6", mixed))
    [unit] = line.report("r6", "filed").units
    assert unit.verdict is Verdict.FAIL and "unit.verify_accel_magnitude" in unit.failed_checks


@pytest.mark.parametrize("line", [{"verify_timeout_s": 0.5}], indirect=True)
def test_no_verification_in_time_files_the_units_as_not_verified(line: Line) -> None:
    line.solver._on_outcome(_run("r3"))
    line.report("r3", "fitted")
    final = line.report("r3", "filed")
    assert all(u.verdict is Verdict.FAIL and u.failed_checks == ["unit.verification"] for u in final.units)
    assert any("no verification from station g1 within 0.5 s" in r for r in final.units[0].reasons)
    record = line.record("V0")
    [check] = [c for c in record.checks if c.name == "verification"]
    assert check.value is None and "test it again" in check.detail
    assert record.verification is not None and record.verification.poses == []
    assert line.solver.status()["verifications_timed_out"] == 1
    line.publish(_verified("r3", _slots()))  # too late: ignored, not filed again
    assert line.solver.intake.wait_until(lambda: line.solver.status()["verifications_ignored"] == 1, 30)


def test_a_verification_replayed_before_the_fit_is_kept_and_used(line: Line) -> None:
    # a run fetched again from the station's retention: its RunVerified comes before the refit hands over
    event = _verified("r4", _slots())
    assert line.solver.intake.replay(STATION, [("events", event.model_dump_json().encode())])
    assert line.solver.intake.wait_until(lambda: line.solver.status()["verifications_early"] == 1, 30)
    line.solver._on_outcome(_run("r4"))
    final = line.report("r4", "filed")
    assert [u.verdict for u in final.units] == [Verdict.UNRATED] * 2
    assert line.record("V1").verification is not None


def test_another_solvers_verification_is_ignored_and_a_run_without_one_is_filed_at_once(line: Line) -> None:
    line.solver.solvers.joined("solver-2")
    theirs = next(f"x{i}" for i in range(1000) if not line.solver.owns(STATION, f"x{i}"))
    line.publish(_verified(theirs, _slots()))
    assert line.solver.intake.wait_until(lambda: line.solver.status()["verifications_ignored"] == 1, 30)
    assert line.solver.status()["verifications_early"] == 0
    mine = next(f"y{i}" for i in range(1000) if line.solver.owns(STATION, f"y{i}"))
    line.solver._on_outcome(_run(mine, verify=False, units=1))
    fitted = line.report(mine, "fitted")
    assert fitted.units[0].parameters is None
    line.report(mine, "filed")
    assert line.record("V0").verification is None
    assert "verification" not in json.loads(next(line.out.glob("V0/*/calibration.json")).read_text())


def test_the_assembler_ignores_a_verification() -> None:
    asm = RunAssembler()
    assert asm.on_event(STATION, _verified("r9", _slots())) == []
    assert not asm.knows(STATION, "r9") and asm.counters["late_blocks"] == 0


def test_a_unit_the_verification_does_not_name_fails_as_not_verified(line: Line) -> None:
    line.solver._on_outcome(_run("r7"))
    line.report("r7", "fitted")
    line.publish(RunVerified(run_id="r7", ended_at="t2", slots=_slots()[:1]))
    by = {u.unit_serial: u for u in line.report("r7", "filed").units}
    assert by["V0"].verdict is Verdict.UNRATED
    assert by["V1"].verdict is Verdict.FAIL and by["V1"].failed_checks == ["unit.verification"]
    assert any("has no slot 1; the unit was not verified" in r for r in by["V1"].reasons)


def test_a_verification_cut_short_fails_every_unit_it_left_short(line: Line) -> None:
    """All that was measured may pass, but a phase the station stopped (an abort) is no verification."""
    line.solver._on_outcome(_run("r8"))
    line.report("r8", "fitted")
    short = [s.model_copy(update={"poses": s.poses[:2]}) for s in _slots()]
    line.publish(RunVerified(run_id="r8", ended_at="t2", slots=short, reason="operator pressed Abort"))
    by = {u.unit_serial: u for u in line.report("r8", "filed").units}
    for u in by.values():
        assert u.verdict is Verdict.FAIL and u.failed_checks == ["unit.verification"], u
        assert any("operator pressed Abort" in r for r in u.reasons)
    # the station's slot missing poses without a word is cut short too
    line.solver._on_outcome(_run("r9"))
    line.report("r9", "fitted")
    line.publish(RunVerified(run_id="r9", ended_at="t2", slots=[short[0], _slots()[1]]))
    by = {u.unit_serial: u for u in line.report("r9", "filed").units}
    assert by["V0"].failed_checks == ["unit.verification"] and by["V1"].verdict is Verdict.UNRATED
    assert any("2 of the routine's 4 verification poses measured" in r for r in by["V0"].reasons)



def test_a_passing_unit_whose_parameters_cannot_be_written_is_not_verified(line: Line) -> None:
    run = _run("r10", units=1)
    ds = run.datasets[0]
    no_z = dataclasses.replace(ds, gyro={axis: g for axis, g in ds.gyro.items() if axis != 2})  # no z rotation
    line.solver._on_outcome(dataclasses.replace(run, datasets=[no_z]))
    fitted = line.report("r10", "fitted")
    assert fitted.units[0].verdict is Verdict.UNRATED and fitted.units[0].parameters is None  # gyro z: no gain
    skipped = _slots(1)[0].model_copy(update={"skipped": True, "poses": [], "reason": "no parameters"})
    line.publish(_verified("r10", [skipped]))
    unit = line.report("r10", "filed").units[0]
    assert unit.verdict is Verdict.FAIL and unit.failed_checks == ["unit.verification"]
    assert any("no parameters could be written into the unit" in r for r in unit.reasons)


def _alive(line: Line, present: bool) -> bool:
    return line.solver.intake.wait_until(lambda: (STATION in line.solver.status()["stations_alive"]) == present, 30)


def test_a_station_started_again_after_its_routine_ends_the_held_run_at_once(
        line: Line, client: Callable[[], zenoh.Session]) -> None:
    first = StationLink(client(), LINE, STATION)  # the station that ran the routine
    assert _alive(line, True)
    line.solver._on_outcome(_run("r9"))
    line.report("r9", "fitted")
    first.close()  # killed while it verifies
    assert _alive(line, False)
    again = StationLink(client(), LINE, STATION)  # started again: it holds nothing of run r9
    try:
        final = line.report("r9", "filed", timeout_s=60)  # long before verify_timeout_s (600 s)
        assert all(u.verdict is Verdict.FAIL and u.failed_checks == ["unit.verification"] for u in final.units)
        why = final.units[0].reasons
        assert any("station g1 came back on the bus without run r9" in r and "will not come" in r for r in why), why
        [check] = [c for c in line.record("V0").checks if c.name == "verification"]
        assert "came back on the bus without run r9" in check.detail
        assert line.solver.status()["verifications_ended"] == 1
    finally:
        again.close()


def _blip(link: StationLink) -> None:
    """What a router restart looks like to the solver: the station's token goes and comes back, the station
    (its retention) stays."""
    link._token.undeclare()
    link._token = link._session.liveliness().declare_token(KEYS.station(STATION, "alive"))


def test_a_station_back_after_a_blip_gets_the_fit_again_and_its_verification_is_fetched_from_it(
        line: Line, client: Callable[[], zenoh.Session]) -> None:
    st = StationLink(client(), LINE, STATION)
    try:
        assert _alive(line, True)
        line.solver._on_outcome(_run("r10"))
        line.report("r10", "fitted")
        # the run as its station retains it, waiting for its fit (its data are _run's, handed to the solver)
        st.retention.add("r10", "events", RunCompleted(run_id="r10", ended_at="t1", segments=0, blocks={})
                         .model_dump_json().encode())
        st._own_runs["r10"] = None
        _blip(st)  # the fitted report could have been lost while it was away: it is sent again
        assert line.solver.intake.wait_until(lambda: line.solver.status()["fitted_reports_repeated"] == 1, 30)
        assert line.report("r10", "fitted").units[0].parameters is not None
        # its verification, published while the router was down: only its retention has it
        st.retention.add("r10", "events", _verified("r10", _slots()).model_dump_json().encode(), ends_run=True)
        line.solver.adopter.request_sweep()
        final = line.report("r10", "filed")
        assert [u.verdict for u in final.units] == [Verdict.UNRATED] * 2
        assert line.record("V0").verification is not None and line.solver.status()["runs_verified"] == 1
    finally:
        st.close()


def test_a_held_run_ends_when_its_station_says_it_does_not_go_on_with_it(line: Line) -> None:
    line.solver._on_outcome(_run("r11"))
    line.report("r11", "fitted")
    key = (STATION, "r11")
    listed = RetainedRun(run_id="r11", complete=False, messages=3, size_bytes=10)
    assert line.solver.hold.judge(key, listed) == Listed()  # a station that does not say what it makes
    assert line.solver.hold.judge(key, listed, True) == Listed()  # it is making it: its verification comes
    assert line.solver.hold.judge(key, None) == Listed()  # not seen coming back: no word on the run
    said = line.solver.hold.judge(key, listed, False)
    assert "station g1 does not go on with run r11" in said.end
    assert line.solver.hold.judge(key, listed.model_copy(update={"complete": True})).fetch


@pytest.mark.parametrize("line", [{"rejoin_grace_s": 0.5}], indirect=True)
def test_a_held_run_ends_when_its_station_stays_off_the_bus_past_the_rejoin_grace(
        line: Line, client: Callable[[], zenoh.Session]) -> None:
    st = StationLink(client(), LINE, STATION)
    assert _alive(line, True)
    line.solver._on_outcome(_run("r12"))
    line.report("r12", "fitted")
    st.close()  # and it does not come back
    final = line.report("r12", "filed")
    reasons = final.units[0].reasons
    assert any("left the bus during the verification of run r12 and has not come back within rejoin_grace_s = 0.5 s"
               in r for r in reasons), reasons
