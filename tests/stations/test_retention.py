"""A station keeps every message of its runs until their final report, bounded, and answers for them; with a
retention folder on disk as well, so that a station started again holds them still."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared.errors import ConfigError, DataError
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
from stations.retention_format import RecordKind, encode_header, encode_preamble, encode_record
from tests.faults.mounts import fill, tmpfs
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


# -- on disk ------------------------------------------------------------------------------------------------
def _on_disk(tmp_path: Path, **bounds: int) -> RetentionConfig:
    return RetentionConfig(dir=tmp_path / "retention", **bounds)


def _run_file(tmp_path: Path, run_id: str, station: str = "st1") -> Path:
    return tmp_path / "retention" / station / f"{run_id}.run"


def test_runs_kept_on_disk_are_held_again_by_the_station_started_again(tmp_path: Path) -> None:
    r = RunRetention(_on_disk(tmp_path), station="st1")
    r.add("r1", "events", b"start")
    r.add("r1", "samples", b"block0")
    r.add("r1", "events", b"end", ends_run=True)
    r.add("r2", "events", b"start")
    r.add("r2", "events", b"completed", verify_next=True)
    r.note_report("r2", b'{"fitted": 1}')
    r.close()  # as a kill leaves it: every record is on disk when add returns
    again = RunRetention(_on_disk(tmp_path), station="st1")
    assert again.listing() == r.listing()
    assert [(x.run_id, x.complete, x.state) for x in again.listing()] == [("r1", True, ""), ("r2", False, "verifying")]
    assert again.messages("r1") == [("events", b"start"), ("samples", b"block0"), ("events", b"end")]
    assert [(i.run_id, i.verifying, i.report) for i in again.interrupted()] == [("r2", True, b'{"fitted": 1}')]
    assert again.size_bytes == r.size_bytes
    assert again.release("r1") and not _run_file(tmp_path, "r1").exists()
    again.add("r3", "events", b"start")  # a new run comes after the ones it found
    assert [x.run_id for x in RunRetention(_on_disk(tmp_path), station="st1").listing()] == ["r2", "r3"]


def test_a_torn_tail_is_cut_at_the_last_whole_record_saying_so(tmp_path: Path,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    r = RunRetention(_on_disk(tmp_path), station="st1")
    r.add("r1", "events", b"start")
    r.add("r1", "samples", b"x" * 100)
    r.close()
    path = _run_file(tmp_path, "r1")
    whole = path.stat().st_size
    with open(path, "ab") as f:  # a record the kill cut in the middle
        f.write(encode_record(RecordKind.SAMPLES, b"y" * 100)[:60])
    again = RunRetention(_on_disk(tmp_path), station="st1")
    assert "run r1: cut the torn tail of its retained file" in caplog.text and "60 bytes after byte" in caplog.text
    assert path.stat().st_size == whole
    assert again.messages("r1") == [("events", b"start"), ("samples", b"x" * 100)]
    again.add("r1", "events", b"end", ends_run=True)  # appended after the cut, whole
    assert RunRetention(_on_disk(tmp_path), station="st1").messages("r1") == [
        ("events", b"start"), ("samples", b"x" * 100), ("events", b"end")]


def test_the_bounds_hold_on_disk_and_a_dropped_run_leaves_no_file(tmp_path: Path) -> None:
    drops: list[str] = []
    r = RunRetention(_on_disk(tmp_path, max_runs=2), lambda rid, *_: drops.append(rid), station="st1")
    for rid in ("r1", "r2", "r3"):
        _fill(r, rid, 2)
    assert drops == ["r1"] and not _run_file(tmp_path, "r1").exists() and _run_file(tmp_path, "r3").exists()
    r.close()
    # started again with a lower bound: the oldest run goes at once, announced as any drop
    again = RunRetention(_on_disk(tmp_path, max_runs=1), lambda rid, *_: drops.append(rid), station="st1")
    assert drops == ["r1", "r2"] and [x.run_id for x in again.listing()] == ["r3"]
    assert sorted(p.name for p in (tmp_path / "retention" / "st1").iterdir()) == ["r3.run"]


def test_a_run_the_station_gave_up_says_so_after_a_restart(tmp_path: Path) -> None:
    r = RunRetention(_on_disk(tmp_path), station="st1")
    r.add("r1", "events", b"start")
    r.abandon("r1", "the station was started again")
    r.add("r1", "events", b"aborted", ends_run=True)
    r.close()
    again = RunRetention(_on_disk(tmp_path), station="st1")
    [run] = again.listing()
    assert (run.state, run.reason, run.complete) == ("abandoned", "the station was started again", True)
    assert again.interrupted() == []


def test_files_it_cannot_read_as_its_own_are_refused_at_start(tmp_path: Path) -> None:
    folder = tmp_path / "retention" / "st1"
    folder.mkdir(parents=True)
    (folder / "r1.run").write_bytes(encode_preamble(9) + encode_record(RecordKind.HEADER, b"{}"))
    with pytest.raises(DataError, match="retention format version 9; this linecal reads version 1"):
        RunRetention(_on_disk(tmp_path), station="st1")
    (folder / "r1.run").write_bytes(encode_header("st2", "r1", 0))
    with pytest.raises(DataError, match="holds run 'r1' of station 'st2', not a run of station 'st1'"):
        RunRetention(_on_disk(tmp_path), station="st1")
    (folder / "r1.run").unlink()
    (folder / ".r2.run.k3j2.tmp").write_bytes(b"LC")  # a run file being made when the station stopped
    assert RunRetention(_on_disk(tmp_path), station="st1").listing() == []
    assert not list(folder.iterdir())


def test_a_retention_folder_it_cannot_write_is_refused_in_one_sentence(tmp_path: Path) -> None:
    (tmp_path / "retention").write_text("a file where the folder should be")
    with pytest.raises(ConfigError, match=r"retention folder .*st1 is not writable: .*\[retention\] dir"):
        RunRetention(_on_disk(tmp_path), station="st1")


def test_a_full_disk_keeps_the_run_in_memory_and_says_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with tmpfs(tmp_path / "retention", 256 * 1024):
        r = RunRetention(_on_disk(tmp_path), station="st1")
        r.add("r1", "events", b"start")
        filled = fill(tmp_path / "retention")
        r.add("r1", "samples", b"z" * 65536)
        assert "the run is kept in memory only" in caplog.text and "No space left on device" in caplog.text
        assert not _run_file(tmp_path, "r1").exists()  # a file with a hole would replay as the run
        r.add("r1", "events", b"end", ends_run=True)
        assert r.messages("r1") == [("events", b"start"), ("samples", b"z" * 65536), ("events", b"end")]
        filled.unlink()
        r.close()


def test_an_older_stations_listing_reads_and_ordinary_runs_are_listed_as_before() -> None:
    old = RetainedRuns.model_validate_json(
        '{"station": "st1", "runs": [{"run_id": "r1", "complete": true, "messages": 3, "size_bytes": 9}]}')
    assert old.runs[0].state == "" and old.runs[0].reason == ""
    assert '"state"' not in old.model_dump_json(exclude_defaults=True)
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
