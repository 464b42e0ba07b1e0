"""The store's look-ups by date and a unit's history: the calibration in force at a moment is the latest whose
run ended at or before it, compared as instants whatever the UTC offsets; on either record database."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pytest

from services.results.store import ResultStore, record_time
from shared.errors import DataError
from shared.records import LimitCheck, Verdict
from tests.record_db import RecordDb
from tests.services.results.units import store_request

# (run id, ended_at, station): the third ends after the second although its text sorts before it
RUNS = (("r1", "2026-01-10T08:00:00+00:00", "g1"), ("r2", "2026-03-01T12:00:00+00:00", "g2"),
        ("r3", "2026-03-01T13:30:00+01:00", "g1"))


def _store(record_db: RecordDb, out: Path) -> ResultStore:
    store = record_db.store(out)
    for i, (run, ended, station) in enumerate(RUNS):
        req = store_request("U1", run_id=run, seed=i)
        update: dict[str, object] = {"ended_at": ended, "station": station}
        if run == "r2":
            update.update(verdict=Verdict.FAIL, checks=[LimitCheck(name="pose_angle_max", value=9.0, high=2.5,
                                                                    passed=False, unit="deg")])
        store.store(req.record.model_copy(update=update), {k: v.encode() for k, v in req.files.items()})
    other = store_request("U2", run_id="r9")
    store.store(other.record.model_copy(update={"ended_at": "2026-02-01T00:00:00+00:00"}),
                {k: v.encode() for k, v in other.files.items()})
    return store


def _at(store: ResultStore, when: datetime) -> str | None:
    found = store.at_file("U1", when)
    return None if found is None else found[0].run_id


def test_the_calibration_in_force_is_the_latest_at_or_before(record_db: RecordDb, tmp_path: Path) -> None:
    store = _store(record_db, tmp_path)
    t1, t2 = record_time(RUNS[0][1]), record_time(RUNS[1][1])
    t3 = record_time(RUNS[2][1])
    assert t3 - t2 == timedelta(minutes=30)  # 12:30 UTC
    assert _at(store, t1 - timedelta(microseconds=1)) is None
    assert _at(store, t1) == "r1"  # at: the run that ended at that very moment is in force
    assert _at(store, t2 - timedelta(seconds=1)) == "r1"
    assert _at(store, t2) == "r2"
    assert _at(store, t3 - timedelta(seconds=1)) == "r2"
    assert _at(store, t3) == "r3"
    assert _at(store, datetime(2027, 1, 1, tzinfo=UTC)) == "r3"
    # a naive moment is UTC; an offset is honoured
    assert _at(store, datetime(2026, 3, 1, 12, 29)) == "r2"
    assert _at(store, datetime(2026, 3, 1, 13, 31, tzinfo=timezone(timedelta(hours=1)))) == "r3"
    found = store.at_file("U1", t2)
    assert found is not None and found[1] == tmp_path.resolve() / "U1" / "r2" / "calibration.json"
    store.close()


def test_history_lists_every_run_with_its_failed_checks(record_db: RecordDb, tmp_path: Path) -> None:
    store = _store(record_db, tmp_path)
    history = store.history("U1")
    assert [(e.row.run_id, e.row.station, e.row.verdict) for e in history] == [
        ("r1", "g1", "PASS"), ("r2", "g2", "FAIL"), ("r3", "g1", "PASS")]
    assert [e.failed_checks for e in history] == [(), ("unit.pose_angle_max",), ()]
    assert [r.run_id for r in store.runs("U2")] == ["r9"]
    assert store.history("U404") == []
    # a record gone from disk is listed with the reason, not skipped
    (tmp_path / "U1" / "r1" / "calibration.json").unlink()
    first = store.history("U1")[0]
    assert first.row.run_id == "r1" and "cannot be read" in first.problem
    store.close()


def test_one_run_by_id_and_bad_times(record_db: RecordDb, tmp_path: Path) -> None:
    store = _store(record_db, tmp_path)
    found = store.run_file("U1", "r2")
    assert found is not None and found[0].verdict is Verdict.FAIL
    assert store.run_file("U1", "r9") is None
    with pytest.raises(DataError, match="not ISO 8601"):
        record_time("yesterday")
    store.close()
