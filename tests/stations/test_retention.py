"""A station keeps every message of its runs until their final report, bounded, and answers for them."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

from shared.records import Verdict
from shared.wire.keys import LineKeys
from shared.wire.messages import Pose, RunAborted, RunCompleted, Segment, SegmentKind
from shared.wire.results import (
    RetainedRuns,
    RetentionNotice,
    RunReport,
    RunSelection,
    RunsInProgress,
    UnitReport,
)
from shared.wire.samples import SampleBlockHeader, decode_block
from stations.link import StationLink
from stations.retention import RetentionConfig, RunRetention
from tests.line.helpers import matched_publisher


def _fill(r: RunRetention, run_id: str, n: int, size: int = 100) -> None:
    for i in range(n):
        r.add(run_id, "samples", bytes([i % 256]) * size)


def test_the_oldest_run_is_dropped_past_max_runs_and_the_drop_is_announced(caplog: pytest.LogCaptureFixture) -> None:
    drops: list[tuple[str, str, list[str]]] = []
    r = RunRetention(RetentionConfig(max_runs=2), lambda *a: drops.append(a))
    _fill(r, "r1", 3)
    _fill(r, "r2", 3)
    assert drops == [] and [x.run_id for x in r.listing()] == ["r1", "r2"]
    _fill(r, "r3", 1)
    assert [d[0] for d in drops] == ["r1"] and drops[0][2] == ["r2", "r3"] and "max_runs = 2" in drops[0][1]
    assert [x.run_id for x in r.listing()] == ["r2", "r3"]
    assert "run r1 dropped from the station's retention" in caplog.text
    r.add("r1", "events", b"late")  # a late message of a dropped run does not bring it back
    assert [x.run_id for x in r.listing()] == ["r2", "r3"] and r.counters["runs_dropped"] == 1


def test_the_byte_ceiling_drops_the_oldest_runs() -> None:
    drops: list[str] = []
    r = RunRetention(RetentionConfig(max_runs=10, max_bytes=2500), lambda rid, *_: drops.append(rid))
    _fill(r, "r1", 10)  # 1000 bytes
    _fill(r, "r2", 10)  # 2000
    assert drops == [] and r.size_bytes == 2000
    _fill(r, "r3", 6)  # 2600 at the sixth: r1 goes
    assert drops == ["r1"] and r.size_bytes == 1600
    assert [(x.run_id, x.messages, x.size_bytes) for x in r.listing()] == [("r2", 10, 1000), ("r3", 6, 600)]


def test_messages_come_back_in_order_and_a_released_run_is_gone() -> None:
    r = RunRetention()
    r.add("r1", "events", b"start")
    r.add("r1", "samples", b"block0")
    r.add("r1", "events", b"end", ends_run=True)
    r.add("r2", "events", b"start")
    assert [(x.run_id, x.complete) for x in r.listing()] == [("r1", True), ("r2", False)]
    assert r.messages("r1") == [("events", b"start"), ("samples", b"block0"), ("events", b"end")]
    assert r.release("r1") and not r.release("r1")
    assert r.messages("r1") is None and r.size_bytes == len(b"start")
    r.add("r1", "samples", b"late")
    assert [x.run_id for x in r.listing()] == ["r2"]


def _header(run_id: str, block: int) -> SampleBlockHeader:
    return SampleBlockHeader(station="st1", run_id=run_id, slot=0, unit_serial="U1", block=block, count=2,
                             rate_hz=100.0, t0_s=0.0)


def test_a_station_answers_for_its_retained_runs_and_releases_them_on_the_final_report(
        client: Callable[[], zenoh.Session]) -> None:
    keys = LineKeys("l")
    pub = StationLink(client(), "l", "st1", RetentionConfig(max_runs=2))
    solver = client()
    notices: queue.Queue[RetentionNotice] = queue.Queue()
    sub = solver.declare_subscriber(keys.station("st1", "retention"),
                                    lambda s: notices.put(RetentionNotice.model_validate_json(s.payload.to_bytes())))
    try:
        seq = np.arange(2, dtype=np.int64)
        for b in range(3):
            pub.samples(_header("st1-a", b), seq + 2 * b, np.full((2, 9), b, dtype=np.int64))
        pub.event(RunCompleted(run_id="st1-a", ended_at="2026-01-01T00:00:00Z", segments=0, blocks={0: 3}))
        pub.event(RunAborted(run_id="st1-b", ended_at="2026-01-01T00:00:00Z", reason="test"))
        listing = [RetainedRuns.model_validate_json(r.ok.payload.to_bytes())
                   for r in solver.get(keys.all_station_runs, timeout=10) if r.ok is not None]
        assert [(x.run_id, x.complete, x.messages) for x in listing[0].runs] == [("st1-a", True, 4),
                                                                                  ("st1-b", True, 1)]
        replies = [r.ok for r in solver.get(keys.station_run("st1", "st1-a"), timeout=10,
                                                  consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
        places = [json.loads(r.attachment.to_bytes()) for r in replies if r.attachment is not None]
        assert [p["i"] for p in places] == [0, 1, 2, 3] and {p["n"] for p in places} == {4}
        assert [p["kind"] for p in places] == ["samples"] * 3 + ["events"]
        blocks = [decode_block(r.payload.to_bytes())[0].block for r in replies[:3]]
        assert blocks == [0, 1, 2]
        missing = [r.err for r in solver.get(keys.station_run("st1", "nope"), timeout=10) if r.err is not None]
        assert "retains no run 'nope'" in missing[0].payload.to_string()
        # a fitted report is not the final word; a filed one is
        reports = solver.declare_publisher(keys.solver_reports)
        unit = UnitReport(unit_serial="U1", slot=0, verdict=Verdict.PASS, status="filed", ack="stored")
        reports.put(RunReport(station="st1", run_id="st1-a", status="fitted", units=[unit]).model_dump_json())
        assert pub.wait_run_report("st1-a", 10, final=False) is not None
        assert [x.run_id for x in pub.retention.listing()] == ["st1-a", "st1-b"]
        reports.put(RunReport(station="st1", run_id="st1-a", status="filed", units=[unit]).model_dump_json())
        rep = pub.wait_run_report("st1-a", 10)
        assert rep is not None and rep.status == "filed"
        assert [x.run_id for x in pub.retention.listing()] == ["st1-b"]
        # two more runs: the oldest retained one goes, and the station says so on the bus
        pub.event(RunAborted(run_id="st1-c", ended_at="2026-01-01T00:00:00Z", reason="test"))
        pub.event(RunAborted(run_id="st1-d", ended_at="2026-01-01T00:00:00Z", reason="test"))
        notice = notices.get(timeout=10)
        assert notice.dropped_run_id == "st1-b" and notice.retained == ["st1-c", "st1-d"]
    finally:
        sub.undeclare()
        pub.close()


def test_the_default_bounds_are_four_runs_and_64_mib() -> None:
    drops: list[str] = []
    r = RunRetention(on_drop=lambda rid, *_: drops.append(rid))
    for i in range(4):  # four runs of the default routine with two IMUs (about 2.3 MB each) are kept
        _fill(r, f"r{i}", 10, 230_000)
    assert drops == []
    _fill(r, "r4", 1)
    assert drops == ["r0"]
    big = b"\x00" * (20 * 1024 * 1024)  # one object, referenced by every message
    r = RunRetention(on_drop=lambda rid, *_: drops.append(rid))
    for i in range(3):
        r.add(f"b{i}", "samples", big)
    assert drops == ["r0"]  # 60 MiB: kept
    r.add("b3", "samples", big)
    assert drops == ["r0", "b0"]  # 80 MiB > 64 MiB, though only four runs


def test_the_listing_says_which_retained_runs_the_station_still_makes(client: Callable[[], zenoh.Session]) -> None:
    keys = LineKeys("l")
    pub = StationLink(client(), "l", "st1")
    solver = client()
    try:
        pub.samples(_header("st1-now", 0), np.arange(2, dtype=np.int64), np.zeros((2, 9), dtype=np.int64))
        pub.retention.add("st1-before", "events", b"{}")  # kept from before a restart: not this process's run
        pub.event(RunAborted(run_id="st1-done", ended_at="2026-01-01T00:00:00Z", reason="test"))
        [reply] = [r.ok for r in solver.get(keys.all_station_runs, timeout=10) if r.ok is not None]
        listing = RetainedRuns.model_validate_json(reply.payload.to_bytes())  # as a solver older than this reads it
        assert [(x.run_id, x.complete) for x in listing.runs] == [
            ("st1-now", False), ("st1-before", False), ("st1-done", True)]
        assert reply.attachment is not None
        assert RunsInProgress.model_validate_json(reply.attachment.to_bytes()).running == ["st1-now"]
    finally:
        pub.close()


def _answers(session: zenoh.Session, key: str, payload: bytes | None) -> tuple[list[zenoh.Sample], list[str]]:
    ok, err = [], []
    for r in session.get(key, payload=payload, timeout=10, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            ok.append(r.ok)
        elif r.err is not None:
            err.append(r.err.payload.to_string())
    return ok, err


def test_a_station_answers_exactly_the_part_of_a_run_a_solver_lacks(client: Callable[[], zenoh.Session]) -> None:
    keys = LineKeys("l")
    pub = StationLink(client(), "l", "st1")
    solver = client()
    try:
        seq = np.arange(2, dtype=np.int64)
        for b in range(4):
            pub.samples(_header("st1-a", b), seq + 2 * b, np.zeros((2, 9), dtype=np.int64))
            pub.event(Segment(run_id="st1-a", index=b, step=0, kind=SegmentKind.STATIC, pose=Pose(), ranges=[]))
        pub.event(RunCompleted(run_id="st1-a", ended_at="2026-01-01T00:00:00Z", segments=4, blocks={0: 4}))
        lacking = RunSelection.holding(segments=[0, 1, 3], blocks={0: [0, 2, 3]})
        ok, err = _answers(solver, keys.station_run("st1", "st1-a"), lacking.model_dump_json().encode())
        places = [json.loads(r.attachment.to_bytes()) for r in ok if r.attachment is not None]
        assert err == [] and [(p["i"], p["kind"]) for p in places] == [(2, "samples"), (5, "events"), (8, "events")]
        assert {(p["n"], p["sent"]) for p in places} == {(9, 3)}
        assert decode_block(ok[0].payload.to_bytes())[0].block == 1
        assert json.loads(ok[1].payload.to_bytes())["index"] == 2
        events = RunSelection(events_only=True, held_segments=[0, 1, 2, 3])
        ok, _ = _answers(solver, keys.station_run("st1", "st1-a"), events.model_dump_json().encode())
        assert [json.loads(r.payload.to_bytes())["type"] for r in ok] == ["run_completed"]
        ok, err = _answers(solver, keys.station_run("st1", "st1-a"), b"[1, 2]")
        assert ok == [] and "is not a RunSelection" in err[0]
        ok, _ = _answers(solver, keys.station_run("st1", "st1-a"), None)  # no selection: the whole run
        assert len(ok) == 9
    finally:
        pub.close()


def test_a_fitted_report_sent_again_after_the_final_word_does_not_replace_it(
        client: Callable[[], zenoh.Session]) -> None:
    keys = LineKeys("l")
    pub = StationLink(client(), "l", "st1")
    reports = matched_publisher(client(), keys.solver_reports)
    try:
        unit = UnitReport(unit_serial="U1", slot=0, verdict=Verdict.PASS, status="filed", ack="stored")
        for status in ("fitted", "filed"):
            reports.put(RunReport(station="st1", run_id="st1-a", status=status, units=[unit]).model_dump_json())
        assert (rep := pub.wait_run_report("st1-a", 10)) is not None and rep.status == "filed"
        reports.put(RunReport(station="st1", run_id="st1-a", status="fitted", units=[unit]).model_dump_json())
        reports.put(RunReport(station="st1", run_id="st1-b", status="fitted", units=[unit]).model_dump_json())
        assert pub.wait_run_report("st1-b", 10, final=False) is not None  # the one after it has come too
        assert (rep := pub.wait_run_report("st1-a", 0)) is not None and rep.status == "filed"
    finally:
        pub.close()
