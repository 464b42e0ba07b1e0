"""Every action on the line has a name behind it: what each role may do, and the audit trail the console writes
for each login, command and export (who, role, from where, to what, how it ended), read on its audit page."""

from __future__ import annotations

from collections.abc import Callable

from starlette.testclient import TestClient

from services.results.audit import AuditTrail
from tests.console.conftest import Commands, login

ACTION = {"X-Linecal-Console": "1"}
URL = "/api/station/g1/command"
START = {"command": "start", "serials": {"0": "NEW-1"}}
ABORT = {"command": "abort", "reason": "jammed"}
HOME = {"command": "home"}
JOG = {"command": "jog", "pan_deg": 10.0, "roll_deg": 0.0, "tilt_deg": -5.0}


def test_each_role_may_do_its_own_and_nothing_more(make_client: Callable[..., TestClient], commands: Commands,
                                                   trail: AuditTrail) -> None:
    allowed = {"vera": set(), "olga": {"start", "abort"}, "emil": {"start", "abort", "home", "jog"}}
    for user, may in allowed.items():
        c = make_client(user)
        for body in (START, ABORT, HOME, JOG):
            r = c.post(URL, json=body, headers=ACTION)
            if body["command"] in may:
                assert r.status_code == 200, (user, body)
            else:
                assert r.status_code == 403 and "may not" in r.json()["error"], (user, body)
        assert (c.get("/api/audit").status_code == 200) == (user == "emil")
        assert (c.get("/audit").status_code == 200) == (user == "emil")
        assert c.get("/api/results").status_code == 200  # everyone looks
    sent = [(p["command"], p["user"]) for _, p in commands.sent]
    assert sent == [("start", "olga"), ("abort", "olga"), ("start", "emil"), ("abort", "emil"), ("home", "emil"),
                    ("jog", "emil")]
    denied = [(r.user, r.role, r.action) for r in trail.entries() if r.outcome == "denied"]
    assert denied == [("vera", "viewer", "start"), ("vera", "viewer", "abort"), ("vera", "viewer", "home"),
                      ("vera", "viewer", "jog"), ("olga", "operator", "home"), ("olga", "operator", "jog")]


def test_commands_exports_and_logins_are_in_the_trail_with_who_where_what_and_how(
        make_client: Callable[..., TestClient], commands: Commands, trail: AuditTrail) -> None:
    c = make_client("emil")
    assert c.post(URL, json={"command": "start", "serials": {"0": "NEW-1", "1": "NEW-2"}}, headers=ACTION).json()[
        "accepted"]
    commands.reply = {"accepted": False, "reason": "station g1 is running batch g1-run-3", "run_id": ""}
    c.post(URL, json=HOME, headers=ACTION)
    c.post(URL, json={"command": "start", "serials": {"0": "bad serial"}}, headers=ACTION)
    c.get("/api/results.csv?verdict=PASS")
    c.get("/export/SN-1/g1-run-2?format=c-header")
    c.get("/files/SN-1/g1-run-2/accelMagData.csv?download=1")
    c.get("/files/SN-1/g1-run-2/accel.png")  # looking at a plot is not an export
    c.post("/logout")
    rows = trail.entries()
    got = [(r.user, r.role, r.source, r.action, r.target, r.outcome) for r in rows]
    assert got == [
        ("emil", "engineer", "testclient", "login", "", "ok"),
        ("emil", "engineer", "testclient", "start", "g1 run g1-run-3", "ok"),
        ("emil", "engineer", "testclient", "home", "g1", "refused"),
        ("emil", "engineer", "testclient", "start", "g1", "invalid"),
        ("emil", "engineer", "testclient", "export", "results.csv", "ok"),
        ("emil", "engineer", "testclient", "export", "SN-1/g1-run-2", "ok"),
        ("emil", "engineer", "testclient", "export", "SN-1/g1-run-2/accelMagData.csv", "ok"),
        ("emil", "engineer", "testclient", "logout", "", "ok"),
    ]
    assert rows[1].detail == "0=NEW-1 1=NEW-2" and "is running batch" in rows[2].detail
    assert "not a valid unit serial" in rows[3].detail and rows[4].detail == "verdict=PASS"
    assert rows[5].detail == "format c-header" and all(r.at.endswith("+00:00") for r in rows)
    assert trail.verify().ok


def test_the_audit_page_lists_newest_first_with_filters_and_checks_the_chain(
        make_client: Callable[..., TestClient], trail: AuditTrail) -> None:
    login(make_client(), "olga", "wrong-password-123")
    c = make_client("emil")
    c.post(URL, json=HOME, headers=ACTION)
    rows = c.get("/api/audit").json()["rows"]
    assert [(r["user"], r["action"], r["outcome"]) for r in rows] == [
        ("emil", "home", "ok"), ("emil", "login", "ok"), ("olga", "login", "failed")]
    assert [r["seq"] for r in c.get("/api/audit?user=olga").json()["rows"]] == [1]
    assert [r["action"] for r in c.get("/api/audit?action=login").json()["rows"]] == ["login", "login"]
    assert c.get("/api/audit?since=2999-01-01").json()["rows"] == []
    assert len(c.get("/api/audit?limit=1").json()["rows"]) == 1
    for bad in ("action=dance", "since=March", "limit=0", "limit=100000"):
        assert c.get(f"/api/audit?{bad}").status_code == 400, bad
    check = c.get("/api/audit/verify").json()
    assert check["ok"] and check["rows"] == 3 and check["head_seq"] == 3
