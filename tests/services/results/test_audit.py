"""The audit trail beside the results index: rows only added, each chained to the one before it by SHA-256;
a row changed, removed or slipped in is found by ``verify``; several writers at once keep the chain; on either
record database."""

from __future__ import annotations

import itertools
import threading
from datetime import UTC, datetime
from pathlib import Path

import pytest

from services.results.audit import AUDIT_FILE, GENESIS, AuditTrail, canonical_json, chain_hash
from shared.errors import DataError
from tests.record_db import RAW_ERRORS, RecordDb


def _fill(trail: AuditTrail) -> None:
    trail.append(user="alice", role="operator", source="10.0.0.7", action="login", outcome="ok",
                 at=datetime(2025, 3, 1, 8, 0, tzinfo=UTC))
    trail.append(user="alice", role="operator", source="10.0.0.7", action="start", target="gimbal-01",
                 outcome="ok", detail="0=SN-1 1=SN-2", at=datetime(2025, 3, 1, 8, 1, tzinfo=UTC))
    trail.append(user="mallory", role="", source="203.0.113.9", action="login", outcome="failed",
                 detail="wrong password", at=datetime(2025, 3, 2, 9, 0, tzinfo=UTC))
    trail.append(user="bob", role="engineer", source="10.0.0.8", action="home", target="gimbal-02", outcome="ok",
                 at=datetime(2025, 3, 2, 9, 5, tzinfo=UTC))


def test_rows_are_chained_and_the_chain_holds(record_db: RecordDb, tmp_path: Path) -> None:
    with record_db.trail(tmp_path / AUDIT_FILE) as trail:
        _fill(trail)
        rows = trail.entries()
        assert [r.seq for r in rows] == [1, 2, 3, 4]
        assert rows[0].prev == GENESIS and all(b.prev == a.hash for a, b in itertools.pairwise(rows))
        # the hash is SHA-256 over the previous hash and the row's canonical JSON (keys sorted, no spaces)
        body = rows[1].body()
        assert canonical_json(body).startswith('{"action":"start","at":"2025-03-01T08:01:00.000000+00:00",')
        assert rows[1].hash == chain_hash(rows[0].hash, body)
        check = trail.verify()
        assert check.ok and check.rows == 4 and (check.head_seq, check.head_hash) == (4, rows[-1].hash)
    if not record_db.postgres:
        assert (tmp_path / AUDIT_FILE).stat().st_mode & 0o777 == 0o600


def test_the_trail_refuses_changes_and_verify_finds_what_was_done_behind_its_back(
        record_db: RecordDb, tmp_path: Path) -> None:
    path = tmp_path / AUDIT_FILE
    with record_db.trail(path) as trail:
        _fill(trail)
    with record_db.raw(path, "audit", scope="line") as run:
        for statement in ("UPDATE audit SET \"user\" = 'nobody' WHERE seq = 2 AND {scope}",
                          "DELETE FROM audit WHERE seq = 3 AND {scope}"):
            with pytest.raises(RAW_ERRORS, match="append-only"):
                run(statement)
    # someone who can write the file or the database drops the triggers and edits a row: the chain shows it
    record_db.drop_triggers(path, "audit")
    with record_db.raw(path, "audit", scope="line") as run:
        run("UPDATE audit SET outcome = 'refused' WHERE seq = 2 AND {scope}")
    with record_db.trail(path) as trail:  # opening it puts SQLite's triggers back
        check = trail.verify()
        assert not check.ok and check.broken_at == 2 and "was changed" in check.reason
    record_db.drop_triggers(path, "audit")
    with record_db.raw(path, "audit", scope="line") as run:
        run("UPDATE audit SET outcome = 'ok' WHERE seq = 2 AND {scope}")
        run("DELETE FROM audit WHERE seq = 3 AND {scope}")  # a failed login made to disappear
    with record_db.trail(path) as trail:
        check = trail.verify()
        assert check.broken_at == 4 and "row 3 is missing" in check.reason
    # a row slipped in with the right number but not chained to its predecessor
    record_db.drop_triggers(path, "audit")
    with record_db.raw(path, "audit", scope="line") as run:
        row4 = run('SELECT seq, at, "user", role, source, action, target, outcome, detail, prev, hash FROM audit '
                   "WHERE seq = 4 AND {scope}")[0]
        run("DELETE FROM audit WHERE seq = 4 AND {scope}")
    with record_db.raw(path, "audit", scope="line") as run:
        columns = '"seq", at, "user", role, source, action, target, outcome, detail, prev, hash'
        marks = ", ".join("?" * 11)
        trail_column = "" if not record_db.postgres else "trail, "
        trail_value = () if not record_db.postgres else ("line",)
        slipped = (3, "2025-03-02T09:00:00.000000+00:00", "bob", "engineer", "10.0.0.8", "home", "gimbal-02", "ok",
                   "", GENESIS, "f" * 64)
        for row in (slipped, row4):
            run(f"INSERT INTO audit ({trail_column}{columns}) VALUES ({'?, ' if trail_value else ''}{marks})",
                (*trail_value, *row))
    with record_db.trail(path) as trail:
        check = trail.verify()
        assert check.broken_at == 3 and "does not follow row 2" in check.reason


def test_filters_and_bounds(record_db: RecordDb, tmp_path: Path) -> None:
    with record_db.trail(tmp_path / AUDIT_FILE) as trail:
        _fill(trail)
        assert [r.seq for r in trail.entries(user="alice")] == [1, 2]
        assert [r.seq for r in trail.entries(action="login")] == [1, 3]
        assert [r.seq for r in trail.entries(since=datetime(2025, 3, 2))] == [3, 4]  # naive: UTC
        assert [r.seq for r in trail.entries(limit=2)] == [3, 4]  # the newest, oldest first
        assert [r.seq for r in trail.entries(newest_first=True)] == [4, 3, 2, 1]
        long = trail.append(user="alice", role="operator", source="10.0.0.7", action="abort", target="gimbal-01",
                            outcome="ok", detail="x" * 5000)
        assert len(long.detail) == 1000 and long.detail.endswith("...(5000 chars)")
        with pytest.raises(DataError, match="not an audited action"):
            trail.append(user="alice", role="operator", source="x", action="dance", outcome="ok")
        assert trail.verify().ok


def test_writers_in_parallel_keep_one_chain(record_db: RecordDb, tmp_path: Path) -> None:
    path = tmp_path / AUDIT_FILE
    trails = [record_db.trail(path) for _ in range(3)]  # as the console and a `linecal console user` command do
    threads = [threading.Thread(target=lambda t=t, i=i: [t.append(user=f"u{i}", role="operator", source="cli",
                                                                  action="export", target=str(n), outcome="ok")
                                                         for n in range(40)]) for i, t in enumerate(trails)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    check = trails[0].verify()
    assert check.ok and check.rows == 120
    for t in trails:
        t.close()


def test_the_trail_is_not_made_where_its_folder_is_missing(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="start the results service first"):
        AuditTrail(tmp_path / "no-results-yet" / AUDIT_FILE)
    with pytest.raises(DataError, match="no audit trail was written there yet"):
        AuditTrail(tmp_path / AUDIT_FILE, create=False)
