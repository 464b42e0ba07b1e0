"""``linecal audit``: the trail listed with its filters, escaped on one line per row; ``linecal audit verify``
walks the chain (exit 1 when it is broken) and, given a head kept from before, finds rows cut off."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime
from pathlib import Path

import pytest

from linecal.cli import main
from services.results.audit import AUDIT_FILE, AuditTrail


@pytest.fixture
def out(tmp_path: Path) -> Path:
    with AuditTrail(tmp_path / AUDIT_FILE) as trail:
        trail.append(user="alice", role="operator", source="10.0.0.7", action="login", outcome="ok",
                     at=datetime(2025, 3, 1, 8, tzinfo=UTC))
        trail.append(user="alice", role="operator", source="10.0.0.7", action="abort", target="gimbal-01",
                     outcome="ok", detail="jammed\nINFO forged", at=datetime(2025, 3, 1, 9, tzinfo=UTC))
        trail.append(user="bob", role="engineer", source="10.0.0.8", action="jog", target="gimbal-02", outcome="ok",
                     at=datetime(2025, 3, 2, 9, tzinfo=UTC))
    return tmp_path


def test_the_trail_is_listed_with_filters_one_escaped_line_per_row(out: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audit", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split("\t") == ["seq", "at", "user", "role", "source", "action", "target", "outcome", "detail"]
    assert len(lines) == 4 and lines[2].endswith("\tjammed\\nINFO forged")  # the newline written escaped
    assert main(["audit", "--out", str(out), "--user", "alice", "--action", "abort"]) == 0
    assert [x.split("\t")[0] for x in capsys.readouterr().out.splitlines()[1:]] == ["2"]
    assert main(["audit", "--file", str(out / AUDIT_FILE), "--since", "2025-03-02"]) == 0
    assert [x.split("\t")[2] for x in capsys.readouterr().out.splitlines()[1:]] == ["bob"]
    assert main(["audit", "--out", str(out), "--limit", "1"]) == 0
    assert [x.split("\t")[0] for x in capsys.readouterr().out.splitlines()[1:]] == ["3"]
    assert main(["audit", "--out", str(out), "--action", "dance"]) == 2
    assert "not an audited action" in capsys.readouterr().err
    assert main(["audit"]) == 2 and "--out RESULTS_DIR" in capsys.readouterr().err
    assert main(["audit", "--out", str(out / "nowhere")]) == 2
    assert "start the results service first" in capsys.readouterr().err


def test_verify_finds_a_changed_row_and_with_a_kept_head_a_tail_cut_off(out: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audit", "verify", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "3 rows, the chain holds" in said
    head = said.split("head ")[1].split()[0]
    assert head.startswith("3:") and len(head) == 66
    assert main(["audit", "verify", "--out", str(out), "--head", head]) == 0
    capsys.readouterr()
    db = sqlite3.connect(out / AUDIT_FILE)
    db.execute("DROP TRIGGER audit_append_only_delete")
    db.execute("DELETE FROM audit WHERE seq = 3")  # the last row cut off: the chain alone cannot see it
    db.commit()
    assert main(["audit", "verify", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["audit", "verify", "--out", str(out), "--head", head]) == 1
    assert "row 3 of the head kept is gone" in capsys.readouterr().out
    db.execute("DROP TRIGGER audit_append_only_update")
    db.execute("UPDATE audit SET detail = 'operator' WHERE seq = 2")
    db.commit()
    db.close()
    assert main(["audit", "verify", "--out", str(out)]) == 1
    assert "the chain is broken at row 2: row 2 was changed" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["audit", "verify", "--out", str(out), "--head", "3:xyz"])
    assert "is not a head; expected SEQ:HASH" in capsys.readouterr().err
