"""Run assembly from events and sample blocks: datasets with their clock and stillness evidence."""

from __future__ import annotations

import numpy as np
import pytest

from services.solver.assembler import RunAssembler, RunFailed, RunReady
from services.solver.config import SolverConfig
from services.solver.retrieval import StationListing
from shared.wire.messages import Pose, RunCompleted, RunStarted, Segment, SegmentKind, SlotInfo, SlotRange
from shared.wire.results import RetainedRun
from shared.wire.samples import SampleBlockHeader

RATE = 256.0


def _started(run_id: str = "r1", segments: int = 4) -> RunStarted:
    return RunStarted(station="st1", line="l", run_id=run_id, started_at="t", routine_name="r", routine_hash="h",
                      routine={}, software_version="0", slots=[SlotInfo(slot=0, unit_serial="U1", rate_hz=RATE)],
                      segments_expected=segments, mounting_deg=(0.0, 0.0, 90.0))


def _segments(run_id: str, period_s: float) -> list[Segment]:
    """A static pose (1 s), then a rotation: still 2 s, rotate 2 s, still 2 s; marks on the station clock."""
    spans = [(SegmentKind.STATIC, 0, 256, 1.0), (SegmentKind.STILL_BEFORE, 300, 812, 2.0),
             (SegmentKind.ROTATION, 812, 1324, 2.0), (SegmentKind.STILL_AFTER, 1324, 1836, 2.0)]
    out = []
    for i, (kind, first, end, expected) in enumerate(spans):
        out.append(Segment(run_id=run_id, index=i, step=0 if kind is SegmentKind.STATIC else 1, kind=kind,
                           pose=Pose(), rotation_axis=None if kind is SegmentKind.STATIC else "x",
                           rotation_angle_deg=None if kind is SegmentKind.STATIC else 180.0,
                           ranges=[SlotRange(slot=0, first_seq=first, end_seq=end)],
                           t_first_s=10.0 + first * period_s, t_end_s=10.0 + end * period_s, expected_s=expected))
    return out


def _feed(asm: RunAssembler, segments: list[Segment], run_id: str = "r1") -> list[object]:
    rng = np.random.default_rng(3)
    seq = np.arange(0, 1836, dtype=np.int64)
    data = rng.integers(-50, 50, size=(len(seq), 9)).astype(np.int64)
    out: list[object] = [*asm.on_event("st1", _started(run_id))]
    for s in segments:
        out += asm.on_event("st1", s)
    header = SampleBlockHeader(station="st1", run_id=run_id, slot=0, unit_serial="U1", block=0, count=len(seq),
                               rate_hz=RATE, t0_s=0.0)
    out += asm.on_block("st1", header, seq, data)
    out += asm.on_event("st1", RunCompleted(run_id=run_id, ended_at="t", segments=len(segments), blocks={0: 1}))
    return out


def test_a_run_becomes_a_dataset_with_its_clock_and_stillness() -> None:
    asm = RunAssembler()
    (ready,) = _feed(asm, _segments("r1", 1 / RATE * 1.02))  # the device's samples come 2 % slow
    assert isinstance(ready, RunReady)
    (d,) = ready.datasets
    assert d.mounting_deg == (0.0, 0.0, 90.0)
    assert d.timing is not None and d.timing.marks == 8
    assert d.timing.measured_period_s == pytest.approx(1.02 / RATE, rel=1e-9)
    assert [s.samples for s in d.timing.segments] == [256, 512, 512, 512]
    assert [s.kind for s in d.stillness] == ["static", "still_before", "still_after"]
    g = d.gyro[0]
    assert g.still_counts == (512, 512) and g.field_raw is not None and g.field_raw.shape == (514, 6)
    assert g.period_s == pytest.approx(1.02 / RATE)  # eq. 7 uses the measured period
    files = d.files()
    header = files["gyroXData.csv"].splitlines()[0].split(",")
    assert {"t_s", "gx", "ax", "mz", "n_averaged", "target_deg"} <= set(header)


def test_without_clock_marks_the_configured_period_is_used() -> None:
    segs = [s.model_copy(update={"t_first_s": None, "t_end_s": None}) for s in _segments("r1", 1 / RATE)]
    (ready,) = _feed(RunAssembler(), segs)
    assert isinstance(ready, RunReady)
    t = ready.datasets[0].timing
    assert t is not None and t.measured_period_s is None and t.period_s == 1 / RATE


def test_a_segment_without_the_slot_fails_the_unit_not_the_assembler() -> None:
    segs = _segments("r1", 1 / RATE)
    segs[0] = segs[0].model_copy(update={"ranges": []})
    (ready,) = _feed(RunAssembler(), segs)
    assert isinstance(ready, RunReady)
    assert "names no sample range" in next(iter(ready.datasets[0].problems.values()))


def test_a_silent_run_expires_and_finished_runs_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    asm = RunAssembler(SolverConfig(idle_timeout_s=60.0))
    asm.on_event("st1", _started("quiet"))
    now = [1000.0]
    monkeypatch.setattr("services.solver.assembler.time.monotonic", lambda: now[0])
    asm.on_event("st1", _segments("quiet", 1 / RATE)[0])
    assert asm.poll() == []
    now[0] += 61.0
    (failed,) = asm.poll()
    assert isinstance(failed, RunFailed) and "nothing was received" in failed.reason
    assert asm.in_progress() == []
    monkeypatch.setattr("services.solver.assembler._FINISHED_KEPT", 3)
    for i in range(5):
        asm.on_event("st1", _started(f"x{i}"))
        asm.on_event("st1", _segments(f"x{i}", 1 / RATE)[0])
        now[0] += 61.0
        asm.poll()
    assert len(asm._finished) == 3


def test_another_stations_messages_do_not_touch_a_run() -> None:
    from shared.wire.messages import RunAborted

    asm = RunAssembler()
    asm.on_event("st1", _started("r1"))
    # a station aborting "r1" under its own key aborts its own run of that id, not st1's
    (failed,) = asm.on_event("st2", RunAborted(run_id="r1", ended_at="t", reason="forged"))
    assert isinstance(failed, RunFailed) and failed.station == "st2"
    assert asm.in_progress() == ["r1"]
    # a run announced for st1 under st2's key is refused
    (refused,) = asm.on_event("st2", _started("r2"))
    assert isinstance(refused, RunFailed) and "under station 'st2'" in refused.reason
    out = [o for s in _segments("r1", 1 / RATE) for o in asm.on_event("st1", s)]
    assert out == [] and asm.in_progress() == ["r1"]


def test_names_with_a_trailing_newline_are_refused() -> None:
    from shared.errors import ConfigError
    from shared.wire.keys import check_chunk

    assert check_chunk("abc", "station") == "abc"
    for bad in ("abc\n", "a/b", "", "x" * 65):
        with pytest.raises(ConfigError):
            check_chunk(bad, "station")


def _held_bytes(asm: RunAssembler) -> int:
    return sum(seq.nbytes + data.nbytes for run in asm._runs.values() for blocks in run.blocks.values()
               for seq, data in blocks.values())


def _ghost_block(run_id: str, n: int, block: int = 0) -> tuple[SampleBlockHeader, np.ndarray, np.ndarray]:
    header = SampleBlockHeader(station="st1", run_id=run_id, slot=0, unit_serial="U1", block=block, count=n,
                               rate_hz=RATE, t0_s=0.0)
    return header, np.arange(n, dtype=np.int64), np.zeros((n, 9), dtype=np.int32)


def test_blocks_of_runs_that_never_start_are_bounded_by_bytes_oldest_dropped_first(
        caplog: pytest.LogCaptureFixture) -> None:
    asm = RunAssembler()
    n = 2**20 // 44  # a block of about 1 MiB as held (8 bytes of sample number and 9 x 4 of counts a sample)
    for i in range(96):
        assert asm.on_block("st1", *_ghost_block(f"ghost-{i}", n)) == []
    assert _held_bytes(asm) <= 64 * 2**20  # the default bound, whatever the time
    kept = asm.in_progress()
    assert "ghost-95" in kept and "ghost-0" not in kept and "ghost-31" not in kept
    assert "dropped 1 sample block(s) (1.0 MiB) of run ghost-0 of station st1: its start never came" in caplog.text


def test_a_started_run_is_not_bounded_and_a_dropped_run_whose_start_comes_is_assembled_anew() -> None:
    asm = RunAssembler(SolverConfig(unstarted_max_bytes=3 * 44 * 100))
    asm.on_event("st1", _started("real"))
    for b in range(5):  # a started run's blocks are the run's: kept
        asm.on_block("st1", *_ghost_block("real", 100, b))
    asm.on_block("st1", *_ghost_block("early", 100))
    for i in range(3):
        asm.on_block("st1", *_ghost_block(f"ghost-{i}", 100))
    assert asm.in_progress() == ["ghost-0", "ghost-1", "ghost-2", "real"]  # "early" went first
    assert asm.counters["unstarted_blocks_dropped"] == 1
    asm.on_event("st1", _started("early"))  # its start after all: it begins again, its blocks to come
    assert asm.has("st1", "early") and not asm.finished("st1", "early")
    assert _held_bytes(asm) == 8 * 44 * 100


def _clock(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    now = [1000.0]
    monkeypatch.setattr("services.solver.assembler.time.monotonic", lambda: now[0])
    return now


def test_a_station_back_within_the_rejoin_grace_keeps_its_run_and_one_still_gone_after_it_loses_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    now = _clock(monkeypatch)
    asm = RunAssembler(SolverConfig(rejoin_grace_s=30.0, grace_s=5.0))
    asm.on_event("st1", _started("r1"))
    assert asm.station_lost("st1") == ["r1"]  # a router restart: every token goes for a moment
    now[0] += 20.0
    assert asm.poll() == []  # longer than grace_s: the rejoin grace is what a gone station has
    assert asm.station_back("st1") == ["r1"]
    now[0] += 60.0
    assert asm.poll() == [] and asm.in_progress() == ["r1"]  # back: the mark is cleared
    asm.on_event("st1", _segments("r1", 1 / RATE)[0])
    asm.station_lost("st1")
    now[0] += 31.0
    (failed,) = asm.poll()
    assert isinstance(failed, RunFailed) and not failed.aborted
    assert "left the bus during run r1 and has not come back within rejoin_grace_s = 30 s" in failed.reason


def _listing(running: set[str] | None = None, **runs: dict[str, object]) -> StationListing:
    """A station's listing of ``runs`` (each with its fields), saying ``running`` are still made (None: the
    station does not say)."""
    return StationListing("st1", [RetainedRun.model_validate({"run_id": rid, "complete": False, "messages": 1,
                                                              "size_bytes": 10, **fields})
                                  for rid, fields in runs.items()], None if running is None else frozenset(running))


def test_a_station_back_on_the_bus_says_by_its_retained_runs_which_of_its_runs_go_on() -> None:
    asm = RunAssembler()
    for rid in ("gone", "cut", "live", "old"):
        asm.on_event("st1", _started(rid))
    assert asm.judge_listing(_listing()) == []  # not seen leaving: a listing without its runs is no verdict
    asm.station_lost("st1")
    asm.station_back("st1")
    asm.on_event("st1", _started("new"))  # a run begun after it came back is not judged by an older listing
    assert asm.judge_listing(_listing(gone={}, old={}, live={}, cut={})) == []  # a station that does not say
    assert asm.take_repairs() == []  # it retains no more of them than came here
    failed = asm.judge_listing(_listing({"live"}, cut={"messages": 3}, live={}, old={"complete": True}))
    reasons = {f.run_id: f.reason for f in failed if isinstance(f, RunFailed)}
    assert set(reasons) == {"gone", "cut"}
    assert "came back on the bus without run gone in its retention: it restarted" in reasons["gone"]
    assert "does not go on with run cut" in reasons["cut"] and "keeps the 3 message(s)" in reasons["cut"]
    assert asm.in_progress() == ["live", "new", "old"]  # still made, or ended at the station (asked for the rest)
    assert [r.run_id for r in asm.take_repairs()] == ["old"]


def _run_with_holes(asm: RunAssembler, run_id: str = "r1") -> list[object]:
    """The run of ``_feed`` cut in two blocks, the second lost on the way; its segment 2 lost too."""
    segs = _segments(run_id, 1 / RATE)
    out: list[object] = [*asm.on_event("st1", _started(run_id))]
    for s in segs[:2] + segs[3:]:
        out += asm.on_event("st1", s)
    seq = np.arange(0, 1836, dtype=np.int64)
    data = np.random.default_rng(3).integers(-50, 50, size=(len(seq), 9)).astype(np.int32)
    head = SampleBlockHeader(station="st1", run_id=run_id, slot=0, unit_serial="U1", block=0, count=900,
                             rate_hz=RATE, t0_s=0.0)
    out += asm.on_block("st1", head, seq[:900], data[:900])
    out += asm.on_event("st1", RunCompleted(run_id=run_id, ended_at="t", segments=4, blocks={0: 2}))
    rest = (head.model_copy(update={"block": 1, "count": 936}), seq[900:], data[900:])
    return [*out, rest, segs[2]]


def test_what_a_run_lacks_after_the_grace_is_asked_of_its_station_and_its_answer_completes_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    now = _clock(monkeypatch)
    asm = RunAssembler(SolverConfig(grace_s=5.0))
    *early, rest, seg = _run_with_holes(asm)
    assert early == [] and asm.poll() == [] and asm.take_repairs() == []  # within the grace: on their way
    now[0] += 6.0
    assert asm.poll() == []
    (ask,) = asm.take_repairs()
    assert (ask.station, ask.run_id) == ("st1", "r1")
    assert ask.held.held_segments == [0, 1, 3] and ask.held.held_blocks == {0: [(0, 1)]}
    assert not ask.held.wants_segment(0) and ask.held.wants_segment(2) and ask.held.wants_block(0, 1)
    now[0] += 6.0
    assert asm.poll() == [] and asm.take_repairs() == []  # one ask out at a time
    assert asm.on_event("st1", seg) == []  # the station's answer, taken in
    (ready,) = asm.on_block("st1", *rest)
    assert isinstance(ready, RunReady) and ready.datasets[0].problems == {}
    assert asm.repair_answered("st1", "r1", True) == []


def test_a_run_fails_naming_what_its_station_does_not_hold_or_did_not_send_in_time(
        monkeypatch: pytest.MonkeyPatch) -> None:
    now = _clock(monkeypatch)
    asm = RunAssembler(SolverConfig(grace_s=5.0, repair_timeout_s=60.0))
    _run_with_holes(asm, "held-not")
    _run_with_holes(asm, "silent")
    now[0] += 6.0
    asm.poll()
    asks = {a.run_id for a in asm.take_repairs()}
    assert asks == {"held-not", "silent"}
    (failed,) = asm.repair_answered("st1", "held-not", True, "station st1 retains no run 'held-not'")
    assert isinstance(failed, RunFailed)
    assert failed.reason.startswith("segment event(s) [2] were not received; slot 0: 1 of 2 sample blocks lost ([1])")
    assert "st1's retention does not hold what is missing (station st1 retains no run 'held-not')" in failed.reason
    assert asm.repair_answered("st1", "silent", False) == []  # no answer: asked again after the grace
    now[0] += 6.0
    asm.poll()
    assert [a.run_id for a in asm.take_repairs()] == ["silent"]
    asm.repair_answered("st1", "silent", False)
    now[0] += 55.0
    (late,) = asm.poll()
    assert isinstance(late, RunFailed) and "did not send them within repair_timeout_s = 60 s" in late.reason


def test_a_run_of_which_its_station_retains_more_than_came_is_asked_for_the_rest() -> None:
    asm = RunAssembler()
    asm.on_event("st1", _started("r1"))
    asm.on_event("st1", _segments("r1", 1 / RATE)[0])
    assert asm.judge_listing(_listing({"r1"}, r1={"messages": 2})) == []
    assert asm.take_repairs() == []  # all it retains came
    asm.judge_listing(_listing({"r1"}, r1={"messages": 5}))  # its end lost in a blip, say
    (ask,) = asm.take_repairs()
    assert ask.held.held_segments == [0]
    assert asm.repair_answered("st1", "r1", True) == []  # not ended here: the rest comes as it is sent
    assert asm.in_progress() == ["r1"]


def test_while_the_solver_itself_has_no_router_no_station_counts_as_gone(monkeypatch: pytest.MonkeyPatch) -> None:
    now = _clock(monkeypatch)
    asm = RunAssembler(SolverConfig(rejoin_grace_s=30.0))
    asm.on_event("st1", _started("r1"))
    asm.station_lost("st1")  # the solver's router went: every station's token with it
    asm.bus(False)
    now[0] += 120.0
    assert asm.poll() == []  # a long router outage: the station may be as well as ever
    asm.bus(True)
    now[0] += 29.0
    assert asm.poll() == []  # its grace runs from the solver's return
    now[0] += 2.0
    (failed,) = asm.poll()
    assert isinstance(failed, RunFailed) and "has not come back within rejoin_grace_s = 30 s" in failed.reason
