"""The whole line in one process over a real router: several stations, a dying station, a late results
service, and malformed messages on every key."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import zenoh

from linecal.routine_check import servo_timing
from services.solver.config import SolverConfig
from shared.records import Verdict
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck, StoreRequest
from stations.routine import plan_routine
from tests.line.conftest import TIME_SCALE
from tests.line.helpers import acked, assert_matches_truth, matched_publisher, records, reports, unit_dirs


def test_several_stations_through_one_router(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=True)
    for i in range(3):
        line.add_station(f"g{i}", slots=2, time_scale=TIME_SCALE, seed=100 + i)
    outcomes = line.run_all(close_after=True)
    assert all(o.completed for o in outcomes.values()), outcomes
    reps = reports(line, 3)
    assert all(r.status == "fitted" for r in reps.values())
    acked(line, 6)
    recs = records(line.out)
    assert len(recs) == 6 and {r.verdict for r in recs} == {Verdict.PASS}
    cfg = line.stations["g0"].config
    planned = plan_routine(cfg.routine(), cfg.gimbal, servo_timing(cfg)).cycle_s
    for rec in recs:
        assert_matches_truth(line, rec)
        assert rec.routine_hash.startswith("sha256:") and rec.format_version == 6
        # the run's length on the station's virtual clock (the same however busy the machine), as planned
        assert rec.cycle_s == pytest.approx(planned, abs=0.5)
        assert rec.verification is not None and rec.verification.fit_wait_s is not None
    assert line.results.wait_plots(60)  # plots follow the acknowledgement, drawn in worker processes
    d = unit_dirs(line.out)[0]
    names = {p.name for p in d.iterdir()}
    assert {"calibration.json", "accelMagData.csv", "gyroXData.csv", "gyroYData.csv", "gyroZData.csv",
            "verification.csv", "accel.png", "mag.png", "gyroX.png", "gyroY.png", "gyroZ.png"} <= names
    assert not any(p.name.startswith(".") for p in d.parent.iterdir())  # no temporary left behind
    assert line.results.store.latest(recs[0].unit_serial).run_id == recs[0].run_id


def test_a_station_that_dies_mid_run(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False, solver=SolverConfig(grace_s=3.0, rejoin_grace_s=3.0))
    line.add_station("ok", slots=1, time_scale=TIME_SCALE, seed=1)
    dying = line.add_station("dies", slots=1, time_scale=TIME_SCALE, seed=2)
    # the station's process goes: its bus session closes in the middle of the grid
    real_segment = dying.agent.capture.segment
    count = 0

    def segment_then_crash(*args: Any, **kwargs: Any) -> None:
        nonlocal count
        real_segment(*args, **kwargs)
        count += 1
        if count == 10:
            dying.session.close()

    dying.agent.capture.segment = segment_then_crash  # type: ignore[method-assign]
    outcomes = line.run_all()
    assert outcomes["ok"].completed and not outcomes["dies"].completed
    reps = reports(line, 2)
    assert reps["ok"].status == "fitted"
    assert reps["dies"].status == "failed" and not reps["dies"].aborted and "left the bus" in reps["dies"].reason
    acked(line, 1)
    assert [r.station for r in records(line.out)] == ["ok"]  # nothing written for the dead station


def test_results_service_started_late_loses_nothing(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False, results=False)
    line.add_station("g", slots=2, time_scale=TIME_SCALE, seed=5)
    assert line.run_all(close_after=True)["g"].completed
    assert reports(line, 1)["g"].status == "fitted"
    d = line.solver.delivery
    assert d.wait_until(lambda: d.counters["retries"] >= 1, 30), "no unanswered store request"
    assert unit_dirs(line.out) == []
    line.start_results()
    acked(line, 2)
    assert len(unit_dirs(line.out)) == 2
    # a record sent again is acknowledged as a duplicate and not written twice
    ack = line.results.handle(StoreRequest(record=records(line.out)[0], files={}))
    assert ack.status == "duplicate"
    assert d.counters["rejected"] == 0 and len(unit_dirs(line.out)) == 2


def test_malformed_messages_on_every_key_are_rejected_and_counted(make_line: Callable[..., Any]) -> None:
    line = make_line(plots=False)
    keys = LineKeys(line.line)
    s = line.session()
    garbage = [b"", b"\x00\xff", b"LCS1\x05\x00\x00\x00{oops", b'{"type": "segment", "run_id": 3}',
               b'{"type": "nonsense"}']
    pubs = [matched_publisher(s, keys.station("bad", leaf)) for leaf in ("samples", "events")]
    for payload in garbage:
        for pub in pubs:
            pub.put(payload)
        s.put(keys.station("bad", "state"), payload)
    intake = line.solver.intake
    assert intake.wait_until(lambda: intake.rejected["samples"] == 5 and intake.rejected["events"] == 5, 30), \
        intake.rejected
    acks: list[StoreAck] = []
    for reply in s.get(keys.results_store, payload=b"{not json", timeout=5.0):
        if reply.ok is not None:
            acks.append(StoreAck.model_validate_json(reply.ok.payload.to_bytes()))
    assert acks and acks[0].status == "rejected"
    assert line.results.counters["rejected"] == 1
    # the line still works afterwards
    line.add_station("g", slots=1, time_scale=TIME_SCALE, seed=9)
    assert line.run_all(close_after=True)["g"].completed
    assert reports(line, 1)["g"].status == "fitted"
    acked(line, 1)
    replies = list(s.get(keys.results_latest("no-such-unit"), timeout=5.0))
    assert replies and replies[0].err is not None
    assert isinstance(s, zenoh.Session)


def test_a_record_says_when_its_device_has_no_sample_counter(make_line) -> None:  # type: ignore[no-untyped-def]
    from linecal.inprocess import sim_station_config
    from stations.imu.line import LineFormat
    from stations.runner import build_station

    line = make_line(plots=False)
    cfg = sim_station_config("nc", line.line, line.endpoint, 1, TIME_SCALE, seed=5)
    no_seq = LineFormat(columns=("tag", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"))
    cfg = cfg.model_copy(update={"slots": [cfg.slots[0].model_copy(update={"adapter": no_seq})]})
    st = build_station(cfg)
    line.stations["nc"] = st
    assert st.run(0).completed
    acked(line, 1)
    (rec,) = records(line.out)
    (note,) = [c for c in rec.checks if c.name == "sample_counter"]
    assert note.passed is None and "lost whole" in note.detail
    assert rec.verdict.value == "PASS"  # a note, not a failure
