"""No run is lost to a solver crash, and every run ends known: filed once acknowledged, or failed.

The whole line in one process over a real router; a solver "crashes" by its bus session closing under it
(what kill -9 does to its peers: the token and subscriptions vanish at once)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh

from linecal.inprocess import InProcessLine
from services.solver.fitting import BatchFitter, FitSettings
from services.solver.ownership import owner
from services.solver.service import SolverConfig, SolverService
from shared.wire.keys import LineKeys
from shared.wire.results import RunReport, StoreAck, StoreRequest
from stations.runner import Station
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import crash_after, records


@pytest.fixture
def solvers(
        fitter_for: Callable[[FitSettings], BatchFitter]) -> Iterator[Callable[[InProcessLine, str], SolverService]]:
    """More solvers on a line (each on its own session), closed at the end."""
    made: list[SolverService] = []

    def make(line: InProcessLine, worker: str) -> SolverService:
        s = SolverService(line.session(), SolverConfig(line=line.line, worker=worker, fit=line.fit,
                                                       batch_window_s=0.2, grace_s=3.0), fitter_for(line.fit))
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def final(station: Station, run_id: str, timeout_s: float = 90.0) -> RunReport:
    report = station.agent.link.wait_run_report(run_id, timeout_s)
    assert report is not None and report.final, report
    return report


def _waits_for_the_fit(line: InProcessLine, station: str, timeout_s: float = 120.0) -> bool:
    """The station finished its routine's steps and waits for the solver's fit (its published phase)."""
    pause = threading.Event()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = line.monitor.states.get(station)
        if st is not None and st.phase == "waiting for the fit":
            return True
        pause.wait(0.05)
    return False


def test_a_run_is_filed_only_once_the_results_service_acknowledged_it(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False, results=False)
    st = line.add_station("g", slots=2, time_scale=TIME_SCALE, seed=5)
    out = st.run(0)
    assert out.completed
    fitted = st.agent.link.wait_run_report(out.run_id, 60, final=False)
    assert fitted is not None and fitted.status == "fitted"
    assert {u.status for u in fitted.units} == {"pending"}
    d = line.solver.delivery
    assert d.wait_until(lambda: d.counters["retries"] >= 1, 30)  # nobody acknowledges yet
    latest = st.agent.link.wait_run_report(out.run_id, 0, final=False)
    assert latest is not None and not latest.final  # without acknowledgements there is no final word
    assert [r.run_id for r in st.agent.link.retention.listing()] == [out.run_id]  # still kept
    line.start_results()
    report = final(st, out.run_id)
    assert report.status == "filed" and report.worker == "solver-1"
    assert [(u.status, u.ack) for u in report.units] == [("filed", "stored"), ("filed", "stored")]
    assert st.agent.link.retention.listing() == []  # released by the final report
    assert line.solver.counters["runs_filed"] == 1 and line.solver.counters["units_filed"] == 2


def test_a_rejected_unit_and_a_unit_whose_record_fails_fail_alone(make_line: Callable[..., Any],
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    line = make_line(plots=False, results=False)
    keys = LineKeys(line.line)
    st = line.add_station("g", slots=3, time_scale=TIME_SCALE, seed=6)
    other = line.add_station("h", slots=1, time_scale=TIME_SCALE, seed=7)
    rejected, broken = "SIM-g-000-1", "SIM-g-000-2"

    def store(query: zenoh.Query) -> None:  # a results service that refuses one unit
        assert query.payload is not None
        rec = StoreRequest.model_validate_json(query.payload.to_bytes()).record
        ack = StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id,
                       status="rejected" if rec.unit_serial == rejected else "stored",
                       reason="its run id clashes with another record" if rec.unit_serial == rejected else "")
        query.reply(query.key_expr, ack.model_dump_json().encode())

    q = line.session().declare_queryable(keys.results_store, store)
    real = line.solver._record

    def record(run: Any, fit: Any, product: Any) -> Any:
        if fit.dataset.unit_serial == broken:
            raise ValueError("a bug in one unit's record")
        return real(run, fit, product)

    monkeypatch.setattr(line.solver, "_record", record)
    outcomes = line.run_all(close_after=False)
    assert all(o.completed for o in outcomes.values())
    report = final(st, outcomes["g"].run_id)
    assert report.status == "failed"
    status = {u.unit_serial: (u.status, u.ack) for u in report.units}
    assert status == {"SIM-g-000-0": ("filed", "stored"), rejected: ("rejected", "rejected"),
                      broken: ("failed", None)}
    assert "clashes" in report.reason and "a bug in one unit's record" in report.reason
    assert final(other, outcomes["h"].run_id).status == "filed"  # the same batch, untouched
    c = line.solver.status()
    assert c["units_filed"] == 2 and c["units_rejected"] == 1 and c["units_failed"] == 1
    assert c["rejects"] == {"messages": 0, "runs": 1, "units_failed": 1, "store": 1}
    q.undeclare()


def test_a_solver_restarted_after_a_crash_files_the_runs_without_the_routine_running_again(
        make_line: Callable[..., Any], solvers: Callable[[InProcessLine, str], SolverService]) -> None:
    line = make_line(plots=False)
    a = line.add_station("a", slots=1, time_scale=TIME_SCALE, seed=11)
    b = line.add_station("b", slots=2, time_scale=TIME_SCALE, seed=12)
    old = line.solver
    crash_after(a, 10, old._session.close)  # the solver dies in the middle of the grid
    ran: dict[str, Any] = {}
    runner = threading.Thread(target=lambda: ran.update(line.run_all()))
    runner.start()
    assert old.fatal.wait(30) and "session closed" in old.fatal_reason
    # the stations carry on to the end of their routines, then wait for a fit to verify: their runs are retained
    for st in (a, b):
        assert _waits_for_the_fit(line, st.config.station), line.monitor.states.get(st.config.station)
    assert [r.complete for r in a.agent.link.retention.listing()] == [False]  # its verification is to come
    assert records(line.out) == []
    new = solvers(line, "solver-1")  # the restart: it fetches the runs, fits them, the stations verify them
    runner.join(timeout=120)
    outcomes = ran
    assert all(o.completed for o in outcomes.values())
    for name, st in (("a", a), ("b", b)):
        report = final(st, outcomes[name].run_id)
        assert report.status == "filed", report.reason
    assert new.counters["runs_fetched"] == 2
    recs = records(line.out)
    assert sorted((r.unit_serial, r.run_id) for r in recs) == sorted(
        (f"SIM-{n}-000-{slot}", outcomes[n].run_id) for n, slots in (("a", 1), ("b", 2)) for slot in range(slots))
    assert a.agent.link.retention.listing() == [] == b.agent.link.retention.listing()


def test_a_solver_killed_mid_run_hands_its_runs_to_the_survivor(
        make_line: Callable[..., Any], solvers: Callable[[InProcessLine, str], SolverService]) -> None:
    line = make_line(plots=False)
    second = solvers(line, "solver-2")
    a = line.add_station("a", slots=1, time_scale=TIME_SCALE, seed=21)
    b = line.add_station("b", slots=1, time_scale=TIME_SCALE, seed=22)
    by_worker = {"solver-1": line.solver, "solver-2": second}
    killed: list[str] = []

    def kill_the_owner() -> None:  # of station a's run: it must move
        rid = a.agent._run_id
        assert rid is not None
        victim = owner("a", rid, by_worker)
        assert victim is not None
        killed.append(victim)
        by_worker[victim]._session.close()

    crash_after(a, 10, kill_the_owner)
    outcomes = line.run_all()
    assert all(o.completed for o in outcomes.values())
    (survivor,) = set(by_worker) - set(killed)
    for name, st in (("a", a), ("b", b)):
        report = final(st, outcomes[name].run_id)
        assert report.status == "filed" and report.worker == survivor, report
    assert by_worker[survivor].counters["runs_fetched"] >= 1  # at least a's run came from its station
    recs = records(line.out)
    assert sorted((r.unit_serial, r.run_id) for r in recs) == [("SIM-a-000-0", outcomes["a"].run_id),
                                                                ("SIM-b-000-0", outcomes["b"].run_id)]
    assert line.results is not None and line.results.counters["duplicates"] == 0  # the dedup was not needed


def test_a_solver_that_joins_mid_run_takes_its_share_and_every_unit_is_filed_once(
        make_line: Callable[..., Any], solvers: Callable[[InProcessLine, str], SolverService]) -> None:
    line = make_line(plots=False)
    names = ["p", "q", "r"]
    stations = {n: line.add_station(n, slots=1, time_scale=TIME_SCALE, seed=30 + i) for i, n in enumerate(names)}
    joined: list[SolverService] = []
    crash_after(stations["p"], 10, lambda: joined.append(solvers(line, "solver-2")))
    outcomes = line.run_all()
    assert all(o.completed for o in outcomes.values()) and len(joined) == 1
    for n in names:
        assert final(stations[n], outcomes[n].run_id).status == "filed"
    moved = [n for n in names if owner(n, outcomes[n].run_id, ["solver-1", "solver-2"]) == "solver-2"]
    # the newcomer fetched the earlier part of its runs from their stations and filed them; the old owner,
    # which had followed them from their start, let them go when they were ready
    assert joined[0].counters["runs_filed"] == len(moved)
    assert line.solver.counters["runs_not_owned"] == len(moved)
    assert line.solver.counters["runs_filed"] == len(names) - len(moved)
    recs = records(line.out)
    assert sorted((r.unit_serial, r.run_id) for r in recs) == sorted(
        (f"SIM-{n}-000-0", outcomes[n].run_id) for n in names)
