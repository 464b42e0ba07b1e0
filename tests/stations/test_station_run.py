"""A simulated station runs the report's routine end to end over a real Zenoh router; its datasets,
fitted with the calibration core, recover the simulator's true parameters."""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from linecal.cli import main
from services.solver.assembler import Outcome, RunFailed, RunReady
from services.solver.config import SolverConfig
from services.solver.fitting import BatchFitter, FitSettings
from services.solver.intake import StationIntake
from shared.bus import BusConfig
from shared.records import SensorCalibration
from shared.sensor_model import SensorKind
from shared.wire.keys import LineKeys
from stations.config import MaestroConfig, SlotConfig, StationConfig
from stations.imu.framed import FrameFormat
from stations.runner import Station, build_station
from stations.sim.world import SimConfig
from tests.stations.conftest import report_routine_file

TIME_SCALE = 50.0


def station_config(name: str, router: str, routine_file: Path | None = None, **sim: object) -> StationConfig:
    """The simulated station; its run ends with the routine's steps (``routine_file``, no verification:
    the intake below only listens, no solver fits, so nothing would come back to write and verify)."""
    return StationConfig(
        station=name, line="test", bus=BusConfig(connect=[router]), routine_file=routine_file,
        maestro=MaestroConfig(port=f"linecalsim://{name}/maestro", timeout_s=0.5),
        slots=[SlotConfig(slot=0, port=f"linecalsim://{name}/imu0"),
               SlotConfig(slot=1, port=f"linecalsim://{name}/imu1", adapter=FrameFormat())],
        simulator=SimConfig(time_scale=TIME_SCALE, **sim),  # type: ignore[arg-type]
    )


@pytest.fixture
def outcomes(client: Callable[[], zenoh.Session]) -> Iterator[queue.Queue[Outcome]]:
    q: queue.Queue[Outcome] = queue.Queue()
    session = client()
    intake = StationIntake(session, SolverConfig(line="test", grace_s=2.0), q.put)
    # the station starts a run only when a solver is on the bus: this intake is the solver's ears
    token = session.liveliness().declare_token(LineKeys("test").solver_alive("test-intake"))
    yield q
    token.undeclare()
    intake.close()


@pytest.fixture
def make_station(router: str, tmp_path: Path) -> Iterator[Callable[..., Station]]:
    made: list[Station] = []
    routine = report_routine_file(tmp_path)

    def make(name: str, **sim: object) -> Station:
        st = build_station(station_config(name, router, routine, **sim))
        made.append(st)
        return st

    yield make
    for st in made:
        st.close()


def test_default_routine_recovers_the_true_parameters(make_station: Callable[..., Station],
                                                      outcomes: queue.Queue[Outcome]) -> None:
    station = make_station("g1", seed=11, garbage_every=400)
    outcome = station.run(0)
    assert outcome.completed, outcome.reason
    ready = outcomes.get(timeout=30)
    assert isinstance(ready, RunReady), getattr(ready, "reason", "")
    assert [d.accel.shape for d in ready.datasets] == [(45, 3), (45, 3)]
    assert all(sorted(d.gyro) == [0, 1, 2] for d in ready.datasets)
    fits = BatchFitter(FitSettings(accel_field=9.81)).fit(ready.datasets)
    assert station.world is not None
    z: list[float] = []
    for fit in fits:
        truth = station.world.truth[fit.dataset.slot]
        for kind in SensorKind:
            result = getattr(fit, kind.value)
            assert isinstance(result, SensorCalibration), getattr(result, "reason", "")
            true = getattr(truth, kind.value)
            gain = np.array(result.gain_diagonal(), dtype=float)
            # eq. 7 with the angle the gimbal really turned (its servos turn 180 +- up to 0.38 deg)
            rtol = 1e-3 if kind is SensorKind.GYRO else 2e-3
            np.testing.assert_allclose(gain, np.diag(true.K), rtol=rtol, err_msg=kind.value)
            if kind is not SensorKind.GYRO:
                z.extend((np.array(result.bias) - true.b) / np.array(result.quality.bias_std))
    # Biases within 3 reported standard deviations: the uncertainty is honest (RMS of z near 1), and no
    # component is far out (over many runs: RMS 1.01 accel, 1.12 mag, max 2.7).
    z_arr = np.abs(np.array(z))
    assert np.sqrt(np.mean(z_arr**2)) < 1.8, z_arr
    assert np.mean(z_arr < 3.0) >= 11 / 12 and z_arr.max() < 4.0, z_arr
    # garbage on the IMU lines was skipped and counted
    stats = [r.source.stats for r in station.agent.readers.values()]
    assert all(s.garbage + s.checksum_errors > 0 for s in stats)


def test_a_maestro_that_stops_answering_aborts_the_run(make_station: Callable[..., Station],
                                                       outcomes: queue.Queue[Outcome]) -> None:
    station = make_station("g2")
    assert station.world is not None
    maestro = station.world.maestro
    real_move = station.agent.gimbal.move
    calls = 0

    def move_then_fail(*args: object, **kwargs: object) -> object:
        nonlocal calls
        calls += 1
        if calls == 5:
            maestro.hang()
        return real_move(*args, **kwargs)  # type: ignore[arg-type]

    station.agent.gimbal.move = move_then_fail  # type: ignore[method-assign]
    outcome = station.run(0)
    assert not outcome.completed
    assert "Maestro on linecalsim://g2/maestro" in outcome.reason and "Get Position" in outcome.reason
    failed = outcomes.get(timeout=10)
    assert isinstance(failed, RunFailed)
    assert "aborted" in failed.reason and failed.serials


def _sim_station_file(tmp_path: Path, name: str, router: str, verify: bool = True) -> Path:
    """A one-slot simulated station's file, as an operator would write it, on the test's router; without
    ``verify`` its routine is the report's without the verification (for a bus where nobody fits)."""
    path = tmp_path / "station.toml"
    routine = "" if verify else f'routine_file = "{report_routine_file(tmp_path).name}"\n'
    path.write_text(f"""
station = "{name}"
line = "test"
{routine}[bus]
connect = ["{router}"]
[maestro]
port = "linecalsim://{name}/maestro"
[[slots]]
slot = 0
port = "linecalsim://{name}/imu0"
[simulator]
time_scale = {TIME_SCALE}
""")
    return path


def test_cli_station_takes_its_batch_from_a_serials_file(router: str, outcomes: queue.Queue[Outcome],
                                                         tmp_path: Path) -> None:
    station_file = _sim_station_file(tmp_path, "cli1", router, verify=False)
    batch = tmp_path / "next-batch"
    batch.write_text("0=IMU-0042\n")
    # this bus has a run assembler, not a solver: nobody reports on the run, so the station does not wait
    assert main(["station", "--config", str(station_file), "--runs", "1", "--serials-file", str(batch),
                 "--report-timeout-s", "0"]) == 0
    assert not batch.exists()  # consumed: the next batch needs a new file
    ready = outcomes.get(timeout=30)
    assert isinstance(ready, RunReady) and [d.unit_serial for d in ready.datasets] == ["IMU-0042"]


def test_cli_station_fails_a_batch_the_solver_did_not_fit(router: str, outcomes: queue.Queue[Outcome],
                                                          client: Callable[[], zenoh.Session], tmp_path: Path,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    """A completed routine is not a filed unit: the station waits for the solver's word and exits 1 when the
    run was not fitted, saying why."""
    from shared.wire.messages import EVENT, RunCompleted
    from shared.wire.results import RunReport

    keys = LineKeys("test")
    s = client()
    reports = s.declare_publisher(keys.solver_reports)

    def on_event(sample: zenoh.Sample) -> None:
        event = EVENT.validate_json(sample.payload.to_bytes())
        if isinstance(event, RunCompleted):  # a solver that lost some of the run's blocks
            reports.put(RunReport(station="cli2", run_id=event.run_id, status="failed",
                                  reason="slot 0: 1 of 20 sample blocks lost").model_dump_json().encode())

    sub = s.declare_subscriber(keys.station("cli2", "events"), on_event)
    station_file = _sim_station_file(tmp_path, "cli2", router)
    assert main(["station", "--config", str(station_file), "--runs", "1", "--serial", "0=IMU-7",
                 "--report-timeout-s", "60"]) == 1
    assert "was not fitted: slot 0: 1 of 20 sample blocks lost" in caplog.text
    sub.undeclare()
