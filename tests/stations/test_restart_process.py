"""``linecal station`` killed after its routine, in the verification wait, and started again on the same state
directory: it names the run at once, on the bus, so that no solver waits for a verification nobody holds. With
other units as its first batch it gives the verification up, saying why in the run's ``run_verified``; with
the run's units still in their slots it takes the verification up again, with the fit the solver sends
again. Separate OS processes; the solver is this test's session (its token, its reports)."""

from __future__ import annotations

import queue
import shutil
from collections.abc import Callable
from pathlib import Path

import zenoh

from shared.records import Verdict
from shared.wire.keys import LineKeys
from shared.wire.messages import EVENT, RunVerified
from shared.wire.results import RetainedRun, RetainedRuns, RunReport, SensorParameters, UnitParameters, UnitReport
from stations.config import RETENTION_FOLDER
from tests.deploy.procs import DEPLOY, Proc, relocated

KEYS = LineKeys("line-a")
SID = "sim-01"
#: The simulated units' nominal parameters (shared/products/sim-imu.toml): what the station writes is not judged here.
PARAMS = UnitParameters(
    accel=SensorParameters(gain=[[5.9875e-4, 0, 0], [0, 5.9875e-4, 0], [0, 0, 5.9875e-4]], bias=[0, 0, 0],
                           output_unit="m/s^2"),
    mag=SensorParameters(gain=[[1.8727e-3, 0, 0], [0, 1.8727e-3, 0], [0, 0, 1.8727e-3]], bias=[0, 0, 0],
                         output_unit="field"),
    gyro=SensorParameters(gain=[[1.5267e-2, 0, 0], [0, 1.5267e-2, 0], [0, 0, 1.5267e-2]], bias=[0, 0, 0],
                          output_unit="deg/s"))


def _station(config: Path, state: Path, *extra: str, name: str) -> Proc:
    return Proc("station", "--config", str(config), "--runs", "1", "--report-timeout-s", "30", "--state-dir",
                str(state), *extra, name=name)


def _listed(solver: zenoh.Session, run_id: str) -> RetainedRun | None:
    for reply in solver.get(KEYS.station_runs(SID), timeout=10):
        if reply.ok is not None:
            listing = RetainedRuns.model_validate_json(reply.ok.payload.to_bytes())
            return next((r for r in listing.runs if r.run_id == run_id), None)
    return None


def _verified(events: queue.Queue[RunVerified], run_id: str, timeout_s: float = 60) -> RunVerified:
    while True:
        event = events.get(timeout=timeout_s)
        if event.run_id == run_id:
            return event


def _report(run_id: str, status: str) -> bytes:
    units = [UnitReport(unit_serial=f"SIM-{SID}-000-{slot}", slot=slot, verdict=Verdict.PASS,
                        status="filed" if status == "filed" else "pending",
                        ack="stored" if status == "filed" else None, parameters=PARAMS if status == "fitted" else None)
             for slot in (0, 1)]
    return RunReport(station=SID, run_id=run_id, status=status, units=units,  # type: ignore[arg-type]
                     worker="test").model_dump_json().encode()


def test_a_station_killed_after_its_routine_names_the_run_when_it_is_started_again(
        tmp_path: Path, router: str, client: Callable[[], zenoh.Session]) -> None:
    config = tmp_path / "station.toml"
    config.write_text(relocated((DEPLOY / "station-sim.toml").read_text().replace("tcp/127.0.0.1:7447", router)))
    solver = client()
    token = solver.liveliness().declare_token(KEYS.solver_alive("test"))  # the station waits for a solver
    verified: queue.Queue[RunVerified] = queue.Queue()

    def on_event(sample: zenoh.Sample) -> None:
        event = EVENT.validate_json(sample.payload.to_bytes())
        if isinstance(event, RunVerified):
            verified.put(event)

    sub = solver.declare_subscriber(KEYS.station(SID, "events"), on_event)
    reports = solver.declare_publisher(KEYS.solver_reports)
    procs: list[Proc] = []
    try:
        state = tmp_path / "state"
        procs.append(first := _station(config, state, name="station"))
        run_id = first.wait_for(r"run \S+ completed", timeout_s=180).split("run ", 1)[1].split()[0]
        first.kill9()  # in the wait for the fit: no solver here fits
        assert (state / RETENTION_FOLDER / SID / f"{run_id}.run").is_file()
        shutil.copytree(state, tmp_path / "state-2")  # the same disk, for the second start below

        # other units in the slots: the verification is given up at once, the reason in every slot
        procs.append(other := _station(config, state, "--serial", "0=OTHER-0", "--serial", "1=OTHER-1",
                                       name="station with other units"))
        given_up = _verified(verified, run_id)
        assert given_up.slots and all("started again during the run's verification" in s.reason
                                      and "not the run's units" in s.reason for s in given_up.slots), given_up
        assert not any(s.poses for s in given_up.slots)
        listed = _listed(solver, run_id)
        assert listed is not None and listed.state == "abandoned" and listed.complete, listed
        other.wait_for(rf"run {run_id}: verification given up")
        other.stop()

        # the run's own units (the simulator's first batch): taken up again, with the fit sent again
        procs.append(again := _station(config, tmp_path / "state-2", name="station again"))
        again.wait_for(rf"run {run_id}: the station was started again during its verification")
        listed = _listed(solver, run_id)
        assert listed is not None and listed.state == "verifying" and not listed.complete, listed
        for _ in range(30):  # sent again until the station's subscription has reached the router
            reports.put(_report(run_id, "fitted"))
            try:
                done = _verified(verified, run_id, timeout_s=2)
                break
            except queue.Empty:
                continue
        else:
            raise AssertionError("the station never verified the run taken up again:\n" + "\n".join(again.lines[-20:]))
        assert [len(s.poses) for s in done.slots] == [4, 4] and not done.reason, done
        reports.put(_report(run_id, "filed"))
        assert again.exit_code(60) == 0, "\n".join(again.lines[-20:])
        assert not (tmp_path / "state-2" / RETENTION_FOLDER / SID / f"{run_id}.run").exists()  # released
    finally:
        for p in procs:
            p.stop()
        sub.undeclare()
        token.undeclare()
