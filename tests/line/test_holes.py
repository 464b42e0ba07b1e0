"""Holes in a run filled from its station's retention: sample blocks and events lost on the way, or a run
whose start the solver did not hear, end filed, each hole fetched from the station; what no retention holds
fails the run, naming it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from linecal.inprocess import InProcessLine
from services.solver.config import SolverConfig
from shared.wire.samples import block_header
from stations.runner import Station
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import assert_matches_truth, records

#: Seconds between the solver's sweeps of the stations' retention: a run whose end was lost is found there.
SWEEP_S = 2.0


def _line(make_line: Callable[..., Any]) -> InProcessLine:
    line: InProcessLine = make_line(plots=False, solver=SolverConfig(grace_s=1.0, adopt_interval_s=SWEEP_S))
    return line


def _lose(station: Station, lost: Callable[[str, bytes], bool], unretained: bool = False) -> list[bytes]:
    """Messages of the station's that ``lost(kind, payload)`` picks never reach the bus (they stay in its
    retention, unless ``unretained``: then the station never kept them either). The messages lost."""
    link = station.agent.link
    gone: list[bytes] = []
    real_put, real_add = link._put, link.retention.add

    def put(pub: zenoh.Publisher, payload: bytes) -> None:
        kind = "samples" if pub is link._samples else "events"
        if lost(kind, payload):
            gone.append(payload)
            return
        real_put(pub, payload)

    def add(run_id: str, kind: Any, payload: bytes, *, ends_run: bool = False, verify_next: bool = False) -> None:
        if not (unretained and lost(kind, payload)):
            real_add(run_id, kind, payload, ends_run=ends_run, verify_next=verify_next)

    link._put = put  # type: ignore[method-assign]
    link.retention.add = add  # type: ignore[method-assign]
    return gone


def _every_fifth_block(kind: str, payload: bytes) -> bool:
    return kind == "samples" and block_header(payload)[0].block % 5 == 3


def _final(st: Station, run_id: str) -> Any:
    report = st.agent.link.wait_run_report(run_id, 120)
    assert report is not None and report.final, report
    return report


def test_sample_blocks_lost_on_the_way_are_fetched_from_the_station_and_the_run_is_filed(
        make_line: Callable[..., Any]) -> None:
    line = _line(make_line)
    holed = line.add_station("holed", slots=2, time_scale=TIME_SCALE, seed=41)
    line.add_station("whole", slots=1, time_scale=TIME_SCALE, seed=42)
    gone = _lose(holed, _every_fifth_block)
    outcomes = line.run_all()
    assert all(o.completed for o in outcomes.values()) and gone
    assert _final(holed, outcomes["holed"].run_id).status == "filed"
    assert _final(line.stations["whole"], outcomes["whole"].run_id).status == "filed"
    recs = records(line.out)
    assert sorted(r.unit_serial for r in recs) == ["SIM-holed-000-0", "SIM-holed-000-1", "SIM-whole-000-0"]
    for rec in recs:
        assert_matches_truth(line, rec)
    assert line.solver.status()["repairs_answered"] >= 1


def test_a_run_whose_start_and_end_were_lost_is_completed_from_the_station(make_line: Callable[..., Any]) -> None:
    line = _line(make_line)
    st = line.add_station("ends", slots=1, time_scale=TIME_SCALE, seed=43)
    gone = _lose(st, lambda kind, payload: kind == "events" and (b'"run_started"' in payload
                                                                  or b'"run_completed"' in payload))
    out = st.run(0)
    assert out.completed and len(gone) == 2
    assert _final(st, out.run_id).status == "filed"
    [rec] = records(line.out)
    assert rec.run_id == out.run_id and rec.verification is not None  # the station verified the fit it got


def test_blocks_no_retention_holds_fail_the_run_naming_them(make_line: Callable[..., Any]) -> None:
    line = _line(make_line)
    st = line.add_station("unkept", slots=1, time_scale=TIME_SCALE, seed=44)
    gone = _lose(st, lambda kind, payload: kind == "samples" and block_header(payload)[0].block == 7,
                 unretained=True)
    out = st.run(0)
    assert len(gone) == 1
    report = _final(st, out.run_id)
    assert report.status == "failed", report
    assert "slot 0: 1 of " in report.reason and "sample blocks lost ([7])" in report.reason
    assert "station unkept's retention does not hold what is missing" in report.reason
    assert records(line.out) == []
