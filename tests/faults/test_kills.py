"""``kill -9`` of each process of the line mid-run, then restarted as a service manager would: no run may be
lost without a logged reason, none filed twice, no half-written unit left behind."""

from __future__ import annotations

import queue
from collections.abc import Callable

from services.solver.status import solver_status
from shared.bus import BusConfig, open_session
from shared.wire.keys import LineKeys
from shared.wire.messages import GimbalState
from tests.deploy.procs import Proc
from tests.faults.line import RUN_TIMEOUT_S, STARTED, Line, Outcome

Record = Callable[[Outcome], Outcome]
KEYS = LineKeys("line-a")


def _check(outcome: Outcome) -> None:
    assert outcome.meets_target, outcome


def test_a_station_killed_mid_run_and_restarted(line: Line, record: Record) -> None:
    line.start_server()
    watcher = open_session(BusConfig(connect=[f"tcp/127.0.0.1:{line.port}"]))
    steps: queue.Queue[int] = queue.Queue()
    watch = watcher.declare_subscriber(KEYS.station("sim-01", "state"),
                                       lambda s: steps.put(GimbalState.model_validate_json(s.payload.to_bytes()).step))
    try:
        victim = line.station("sim-01", 1)
        other = line.station("sim-02", 2)
        victim.wait_for(STARTED)
        while steps.get(timeout=120) < 2:  # well into the routine: the solver knows the run
            pass
        victim.kill9()
    finally:
        watch.undeclare()
        watcher.close()
    again = line.restart(victim)
    assert again.exit_code(300) == 0, "\n".join(again.lines[-20:])
    assert other.exit_code(300) == 0, "\n".join(other.lines[-20:])
    assert line.solver is not None
    # the killed run ends once the station is back: the station started again finds it on its disk and
    # aborts it, the solver says why in its log and its status
    said = line.solver.wait_for(r"run sim-01-\S+ (of station \S+ )?not fitted")
    killed = said.split("run ", 1)[1].split(" ", 1)[0]
    # the station started again aborts it, unless the solver, seeing it does not go on, failed it first
    again.wait_for(r"run sim-01-\S+ aborted: the station was started again during the run's routine|"
                   r"run sim-01-\S+ of station sim-01 \(run before this station process started\) failed in solver")
    [status] = solver_status(BusConfig(connect=[f"tcp/127.0.0.1:{line.port}"]), "line-a")
    assert [f["run_id"] for f in status["runs_failed_latest"]] == [killed], status["runs_failed_latest"]
    line.close()
    outcome = record(line.account("station killed", others=["sim-02"],
                                  note="its units were never measured: the run ends once the station is back "
                                       "(it finds the run on its disk and aborts it, or the solver fails it "
                                       "seeing it does not go on), the solver's log and status say why"))
    _check(outcome)
    assert outcome.expected == 3 and outcome.filed == 2 and outcome.aborted == 1


def test_a_station_killed_after_its_routine_and_restarted(line: Line, record: Record) -> None:
    line.start_server()
    victim = line.station("sim-01", 1)
    other = line.station("sim-02", 2)
    run_id = victim.wait_for(r"run \S+ completed", timeout_s=RUN_TIMEOUT_S).split("run ", 1)[1].split()[0]
    victim.kill9()  # in its verification: waiting for the fit, or writing and verifying the units
    again = line.restart(victim)
    # started with the run's units in their slots (the simulator's first batch): it takes the verification up
    again.wait_for(rf"run {run_id}: verification taken up again")
    assert again.exit_code(300) == 0, "\n".join(again.lines[-20:])
    assert other.exit_code(300) == 0, "\n".join(other.lines[-20:])
    line.close()
    outcome = record(line.account("station killed after its routine, restarted", others=["sim-02"],
                                  note="the station started again takes the run's verification up again and "
                                       "the solver sends its fit again"))
    _check(outcome)
    assert outcome.expected == outcome.filed == 2, outcome


def test_the_results_service_killed_mid_run_and_restarted(line: Line, record: Record) -> None:
    line.start_server()
    stations = line.two_stations()
    assert line.results is not None
    line.results.kill9()
    for st in stations:  # the runs end, their records wait in the solver's spool
        st.wait_for(r"run \S+ completed")
    results = line.restart(line.results)
    for name in ("sim-01", "sim-02"):
        for slot in (0, 1):
            results.wait_for(rf"stored SIM-{name}-000-{slot} ", timeout_s=120)
    assert line.wait_stations() == {"sim-01": 0, "sim-02": 0}
    line.close()
    outcome = record(line.account("results service killed", others=["sim-01", "sim-02"]))
    _check(outcome)
    assert outcome.filed == outcome.expected == 2


def test_the_solver_killed_mid_run_and_restarted(line: Line, record: Record) -> None:
    line.start_server()
    line.two_stations()
    assert line.solver is not None
    line.solver.kill9()
    line.restart(line.solver).wait_for(r"solver \S+ ready")
    codes = line.wait_stations()
    line.close()
    outcome = record(line.account("solver killed", others=[],
                                  note="the solver started again fetches the runs from the stations' retention"))
    _check(outcome)
    assert outcome.expected == outcome.filed == 2, outcome
    assert codes == {"sim-01": 0, "sim-02": 0}, codes


def test_one_of_two_solvers_killed_mid_batch(line: Line, record: Record) -> None:
    second = line.deploy / "solver-2.toml"
    text = (line.deploy / "solver.toml").read_text().replace('worker = "solver-1"', 'worker = "solver-2"')
    second.write_text(text.replace("solver-spool", "solver-spool-2"))
    line.start_server()
    survivor = line._start(Proc("solver", "--config", str(second), name="solver-2"))
    survivor.wait_for(r"solver solver-2 ready")
    assert line.solver is not None
    line.solver.wait_for(r"solver solver-2 joined the line")
    names = ["sim-01", "sim-02", "sim-03"]  # three runs: the killed solver owns some of them
    stations = [line.station(n, i + 1) for i, n in enumerate(names)]
    for st in stations:
        st.wait_for(STARTED)
    line.solver.kill9()
    codes = line.wait_stations()
    line.close()
    outcome = record(line.account("one of two solvers killed", others=[],
                                  note="the survivor takes the killed solver's runs over from the stations"))
    _check(outcome)
    assert outcome.expected == outcome.filed == 3, outcome
    assert codes == dict.fromkeys(names, 0), codes


def test_the_router_killed_mid_run_and_restarted(line: Line, record: Record) -> None:
    line.start_server()
    line.two_stations()
    assert line.router is not None
    line.router.kill9()
    line.restart(line.router).wait_for("router ready")
    codes = line.wait_stations()
    line.close()
    outcome = record(line.account("router killed", others=[],
                                  note="what the stations sent while it was down is fetched from their retention"))
    _check(outcome)
    assert outcome.expected == outcome.filed == 2, outcome
    assert codes == {"sim-01": 0, "sim-02": 0}, codes
