"""The console's application against a real results store and a real line view: logins and sessions, path
safety, search and CSV export, batch validation, station commands."""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

import pytest
from starlette.testclient import TestClient

from linecal import __version__
from linecal.console.auth import COOKIE
from linecal.console.config import ConsoleConfig
from linecal.console.live import LineView
from linecal.console.users import Accounts, Role
from services.results.audit import AuditTrail
from services.results.export import ExportFormat, export
from shared.records import load_record
from tests.console.conftest import BASE_URL, CHEAP, USERS, Clock, Commands, login

ACTION = {"X-Linecal-Console": "1"}


def test_without_accounts_on_loopback_everything_is_open_as_user_local(make_client: Callable[..., TestClient],
                                                                        trail: AuditTrail) -> None:
    c = make_client(auth=False)
    assert c.get("/api/line").status_code == 200
    assert c.get("/").status_code == 200 and "linecal console" in c.get("/").text
    assert c.get("/api/me").json()["user"] == "local"
    assert c.get("/login", follow_redirects=False).headers["location"] == "/"
    assert c.get("/export/SN-1/g1-run-2?format=json").status_code == 200
    assert [(r.user, r.action) for r in trail.entries()] == [("local", "export")]  # still audited


@pytest.mark.parametrize("path", ["/", "/results", "/unit/SN-1", "/station/g1", "/audit", "/charts"])
def test_a_page_without_a_session_goes_to_the_login_page_and_back(make_client: Callable[..., TestClient],
                                                                  path: str) -> None:
    c = make_client()
    r = c.get(path + "?x=1", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/login?next={quote(path + '?x=1', safe='')}"
    assert 'name="next" value="' + path + '?x=1"' in c.get(r.headers["location"]).text
    done = login(c, "emil", next_url=path + "?x=1")
    assert done.status_code == 303 and done.headers["location"] == path + "?x=1"
    assert c.get(path).status_code == 200


@pytest.mark.parametrize("path", ["/api/line", "/api/results", "/api/results.csv", "/static/line.js",
                                  "/files/SN-1/g1-run-2/calibration.json", "/api/unit/SN-1", "/api/events",
                                  "/export/SN-1/g1-run-2?format=c-header", "/api/me", "/api/audit",
                                  "/api/control", "/api/control/flags"])
def test_a_session_is_required_on_every_route(make_client: Callable[..., TestClient], path: str) -> None:
    c = make_client()
    assert c.get(path).status_code == 401
    c.cookies.set(COOKIE, "not-a-session-of-this-console")
    assert c.get(path).status_code == 401
    c.cookies.clear()
    login(c, "emil")
    if path != "/api/events":  # an endless stream; its refusal is what matters
        assert c.get(path).status_code == 200
    for public in ("/login", "/static/style.css", "/favicon.ico"):
        assert make_client().get(public).status_code == 200


def test_the_cookie_is_a_random_session_id_httponly_strict_and_logout_ends_it(
        make_client: Callable[..., TestClient], accounts: Accounts) -> None:
    c = make_client()
    r = login(c, "olga")
    cookie = r.headers["set-cookie"]
    token = c.cookies[COOKIE]
    assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower() and "secure" not in cookie.lower()
    assert len(token) >= 40 and USERS["olga"][1] not in token and accounts.get("olga").password_hash not in cookie
    other = make_client()
    login(other, "olga")
    assert other.cookies[COOKIE] != token  # a new id per login
    assert c.get("/api/me").json() == {"user": "olga", "role": "operator", "permissions": ["abort", "start", "view"]}
    out = c.post("/logout", follow_redirects=False)
    assert out.status_code == 303 and out.headers["location"] == "/login"
    c.cookies.set(COOKIE, token)  # the id kept after logging out opens nothing
    assert c.get("/api/me").status_code == 401
    assert other.get("/api/me").status_code == 200  # the other session goes on


def test_a_session_ends_when_idle_or_too_old(make_client: Callable[..., TestClient], clock: Clock) -> None:
    c = make_client("olga")
    idle = ConsoleConfig.model_fields["login"].default.session_idle_s
    clock.advance(idle - 1)
    assert c.get("/api/me").status_code == 200  # used: its idle time starts again
    clock.advance(idle - 1)
    assert c.get("/api/me").status_code == 200
    clock.advance(idle + 1)
    assert c.get("/api/me").status_code == 401
    r = c.get("/results", follow_redirects=False)
    assert r.headers["location"].startswith("/login?next=")
    c = make_client("olga")
    policy = ConsoleConfig.model_fields["login"].default
    for _ in range(int(policy.session_max_s // (idle / 2)) + 1):
        clock.advance(idle / 2)
        c.get("/api/me")
    assert c.get("/api/me").status_code == 401  # however busy, it ends after session_max_s


def test_a_removed_account_or_new_password_ends_its_sessions(make_client: Callable[..., TestClient],
                                                             tmp_path: Path, results_dir: Path, view: LineView,
                                                             commands: Commands, trail: AuditTrail,
                                                             clock: Clock) -> None:
    from linecal.console.app import create_app
    from linecal.console.trail import ConsoleAudit
    from linecal.console.users import read_accounts, write_accounts
    from tests.console.conftest import console_config, make_accounts

    path = tmp_path / "console-users.json"
    accounts = make_accounts()
    write_accounts(path, {n: accounts.get(n) for n in USERS})  # type: ignore[misc]
    on_file = Accounts.load(path, CHEAP, clock)  # the file is looked at again once a second of this clock
    app = create_app(console_config(results_dir), view, commands, audit=ConsoleAudit(trail), accounts=on_file,
                     clock=clock)
    with TestClient(app, base_url=BASE_URL) as olga, TestClient(app, base_url=BASE_URL) as emil:
        login(olga, "olga")
        login(emil, "emil")
        kept = read_accounts(path)
        kept["emil"] = kept["emil"].model_copy(update={"role": Role.OPERATOR})  # demoted
        del kept["olga"]
        write_accounts(path, kept)
        clock.advance(2)
        assert olga.get("/api/me").status_code == 401
        assert emil.get("/api/me").json()["role"] == "operator"
        assert login(olga, "olga").status_code == 401


def test_failed_logins_back_off_then_lock_out_and_each_is_logged_with_its_address(
        make_client: Callable[..., TestClient], clock: Clock, trail: AuditTrail,
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="linecal.console")
    c = make_client()
    policy = ConsoleConfig.model_fields["login"].default
    codes = []
    for _ in range(300):  # a password guesser, as fast as it can
        codes.append(login(c, "olga", "guess-guess-guess").status_code)
    assert codes[: policy.backoff_after] == [401] * policy.backoff_after
    assert set(codes[policy.backoff_after:]) == {429}  # held back: the password is not even checked
    r = login(c, "olga")
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0 and "try again in" in r.text
    failed = [m for m in caplog.messages if "login failed" in m]
    assert len(failed) == policy.backoff_after and all("from testclient" in m for m in failed), failed
    held = [m for m in caplog.messages if "login throttled" in m]
    assert len(held) == 1  # the attempts held back are said once, not 297 times
    # waiting as told lets the guesser try again, until the lock-out
    for _ in range(policy.lockout_after - policy.backoff_after):
        clock.advance(policy.backoff_max_s)
        assert login(c, "olga", "guess-guess-guess").status_code == 401
    clock.advance(policy.backoff_max_s)
    locked = login(c, "olga")  # even the right password: the account is locked out
    assert locked.status_code == 429 and "locked" in [r.outcome for r in trail.entries()][-1]
    clock.advance(policy.lockout_s + 1)
    assert login(c, "olga").status_code == 303  # the lock-out ends by itself
    rows = trail.entries(action="login")
    assert rows[-1].outcome == "ok" and {r.source for r in rows} == {"testclient"}
    assert [r.outcome for r in rows].count("failed") == policy.lockout_after
    assert "wrong password" in rows[0].detail
    assert "298 attempt(s) held back before it" in rows[policy.backoff_after + 1].detail  # 297 guesses and olga


def test_an_unknown_user_fails_the_same_way_and_the_name_is_logged_escaped(
        make_client: Callable[..., TestClient], trail: AuditTrail, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="linecal.console")
    c = make_client()
    r = login(c, "olga\nINFO forged", "whatever-it-is-12")
    assert r.status_code == 401 and "Wrong user name or password" in r.text
    assert not [m for m in caplog.messages if "\n" in m]
    assert trail.entries()[-1].detail.startswith("no such account")


def test_file_routes_serve_only_files_of_a_unit_directory(make_client: Callable[..., TestClient], results_dir: Path,
                                                          tmp_path: Path) -> None:
    c = make_client("vera")
    good = c.get("/files/SN-1/g1-run-2/calibration.json")
    assert good.status_code == 200
    assert good.content == (results_dir / "SN-1" / "g1-run-2" / "calibration.json").read_bytes()
    assert c.get("/files/SN-1/g1-run-2/accel.png").content == b"\x89PNG fake plot"
    dl = c.get("/files/SN-1/g1-run-2/accelMagData.csv?download=1")
    assert dl.headers["content-disposition"] == 'attachment; filename="SN-1-g1-run-2-accelMagData.csv"'
    secret = tmp_path / "secret.txt"
    secret.write_text("not for the browser")
    (results_dir / "SN-1" / "g1-run-2" / "link.txt").symlink_to(secret)  # a link out of the results directory
    for path in ["/files/SN-1/g1-run-2/..%2F..%2Findex.sqlite", "/files/SN-1/..%2F..%2F/index.sqlite",
                 "/files/SN-1/g1-run-2/%2E%2E", "/files/../SN-1/g1-run-2/calibration.json",
                 "/files/SN-1/g1-run-2/..", "/files/SN-1/..%2Fg1-run-1/calibration.json",
                 "/files/SN-1/g1-run-2/.hidden", "/files/SN-1/g1-run-2/link.txt", "/files/SN-1/g1-run-2/missing.csv",
                 "/files/%2E%2E/results/index.sqlite", "/files/SN-1/g1-run-2/%2Fetc%2Fpasswd"]:
        r = c.get(path)
        assert r.status_code == 404, path
        assert b"not for the browser" not in r.content and b"SQLite" not in r.content


def _csv(c: TestClient, query: str) -> list[dict[str, str]]:
    r = c.get(f"/api/results.csv{query}")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "attachment" in r.headers["content-disposition"]
    return list(csv.DictReader(io.StringIO(r.text)))


def test_csv_export_is_the_selection(make_client: Callable[..., TestClient]) -> None:
    c = make_client("vera")
    rows = _csv(c, "")
    assert [(r["unit_serial"], r["run_id"]) for r in rows] == [  # newest first
        ("SN-3", "g2-run-1"), ("SN-2", "g2-run-1"), ("SN-1", "g1-run-2"), ("SN-1", "g1-run-1")]
    assert rows[0] == {"unit_serial": "SN-3", "run_id": "g2-run-1", "station": "g2", "line": "l", "verdict": "FAIL",
                       "ended_at": "2025-03-03T11:00:00+00:00", "path": "SN-3/g2-run-1"}
    assert [r["unit_serial"] for r in _csv(c, "?station=g2")] == ["SN-3", "SN-2"]
    assert [r["run_id"] for r in _csv(c, "?serial=sn-1")] == ["g1-run-2", "g1-run-1"]
    assert [r["unit_serial"] for r in _csv(c, "?verdict=PASS")] == ["SN-2", "SN-1"]
    assert [r["unit_serial"] for r in _csv(c, "?from=2025-03-02&to=2025-03-02")] == ["SN-2", "SN-1"]
    assert [r["unit_serial"] for r in _csv(c, "?from=2025-03-03")] == ["SN-3"]
    assert [r["run_id"] for r in _csv(c, "?to=2025-03-01")] == ["g1-run-1"]
    assert c.get("/api/results.csv?from=March").status_code == 400
    assert c.get("/api/results.csv?verdict=GOOD").status_code == 400


def test_yield_per_station_and_day(make_client: Callable[..., TestClient]) -> None:
    data = make_client("vera").get("/api/results").json()
    assert data["yield"]["station"] == [{"key": "g1", "passed": 1, "total": 2, "yield": 0.5},
                                        {"key": "g2", "passed": 1, "total": 2, "yield": 0.5}]
    assert [(d["key"], d["passed"], d["total"]) for d in data["yield"]["day"]] == [
        ("2025-03-01", 0, 1), ("2025-03-02", 2, 2), ("2025-03-03", 0, 1)]


def test_validation_endpoint(make_client: Callable[..., TestClient]) -> None:
    c = make_client("vera")

    def check(*serials: str) -> dict[str, object]:
        r = c.post("/api/validate", json={"serials": list(serials)})
        assert r.status_code == 200
        return r.json()  # type: ignore[no-any-return]

    res = check("NEW-1", "", "SN-1", "SN-3")
    assert res["ok"] is True
    assert [(s["ok"], s["empty"], s["retest"]) for s in res["slots"]] == [  # type: ignore[index]
        (True, False, False), (True, True, False), (True, False, True), (True, False, False)]  # SN-3 only FAILed
    bad = check("IMU 1", "a/b", ".hidden", "X" * 65, "X" * 64)
    assert bad["ok"] is False
    assert [s["ok"] for s in bad["slots"]] == [False, False, False, False, True]  # type: ignore[index]
    assert "not a valid unit serial" in bad["slots"][0]["error"]  # type: ignore[index]
    dup = check("NEW-1", "NEW-2", "NEW-1")
    assert dup["ok"] is False and [s["ok"] for s in dup["slots"]] == [True, True, False]  # type: ignore[index]
    assert "already in slot 0" in dup["slots"][2]["error"]  # type: ignore[index]
    empty = check("", " ")
    assert empty["ok"] is False and "at least one" in str(empty["error"])
    assert c.post("/api/validate", json={"serials": "SN-1"}).status_code == 400
    assert c.post("/api/validate", content=b"{").status_code == 400


def test_start_is_validated_before_anything_is_sent(make_client: Callable[..., TestClient], commands: Commands,
                                                    view: LineView) -> None:
    c = make_client("emil")
    url = "/api/station/g1/command"
    start = {"command": "start", "serials": {"0": "NEW-1", "1": "bad serial"}}
    assert c.post(url, json=start).status_code == 403  # without the console's header
    r = c.post(url, json=start, headers=ACTION)
    assert r.status_code == 400 and "slot 1" in r.json()["error"]
    dup = {"command": "start", "serials": {"0": "NEW-1", "1": "NEW-1"}}
    assert c.post(url, json=dup, headers=ACTION).status_code == 400
    assert c.post("/api/station/bad%20id/command", json={"command": "home"}, headers=ACTION).status_code == 400
    assert c.post(url, json={"command": "dance"}, headers=ACTION).status_code == 400
    assert commands.sent == []
    ok = c.post(url, json={"command": "start", "serials": {"0": " NEW-1 ", "1": ""}}, headers=ACTION)
    assert ok.json() == commands.reply
    assert commands.sent == [("g1", {"command": "start", "serials": {"0": "NEW-1", "1": ""}, "user": "emil"})]
    card = view.snapshot()["stations"][0]
    assert card["run_status"] == "starting" and card["run_id"] == "g1-run-3"
    assert [s["serial"] for s in card["slots"]] == ["NEW-1", ""]
    commands.reply = {"accepted": False, "reason": "busy", "run_id": ""}
    c.post(url, json={"command": "start", "serials": {"0": "NEW-9"}}, headers=ACTION)
    assert [s["serial"] for s in view.snapshot()["stations"][0]["slots"]] == ["NEW-1", ""]  # a refusal changes nothing
    jog = {"command": "jog", "pan_deg": 10, "roll_deg": 0, "tilt_deg": -5}
    assert c.post(url, json=jog, headers=ACTION).status_code == 200
    assert commands.sent[-1] == ("g1", {**jog, "user": "emil"})
    c.post(url, json={**jog, "user": "olga"}, headers=ACTION)  # the page cannot name another sender
    assert commands.sent[-1] == ("g1", {**jog, "user": "emil"})


def test_unit_history_latest_first(make_client: Callable[..., TestClient]) -> None:
    c = make_client("vera")
    data = c.get("/api/unit/SN-1").json()
    assert [h["row"]["run_id"] for h in data["history"]] == ["g1-run-2", "g1-run-1"]
    latest = data["history"][0]
    assert latest["record"]["verdict"] == "PASS" and "accel.png" in latest["files"]
    assert "calibration.json" in latest["files"] and "accelMagData.csv" in latest["files"]
    assert c.get("/api/unit/NOBODY").status_code == 404
    assert c.get("/api/unit/..").status_code == 404


def test_event_stream_sends_the_line_snapshot(results_dir: Path, view: LineView, commands: Commands,
                                              trail: AuditTrail) -> None:
    import json
    import threading

    from linecal.console.app import create_app
    from linecal.console.trail import ConsoleAudit
    from tests.console.conftest import console_config

    stopping = threading.Event()
    app = create_app(console_config(results_dir), view, commands, audit=ConsoleAudit(trail), accounts=None,
                     stopping=stopping)
    with TestClient(app, base_url=BASE_URL) as c, \
            c.stream("GET", "/api/events") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for text in r.iter_lines():
            if text.startswith("data: "):
                snap = json.loads(text[6:])
                break
        stopping.set()  # the stream ends at its next look
    assert snap["line"] == "test-line" and [s["station"] for s in snap["stations"]] == ["g1"]
    assert snap["solver"] == {"alive": False, "workers": []}


def test_favicon_is_an_svg_on_every_page_and_the_login_page(make_client: Callable[..., TestClient]) -> None:
    c = make_client()
    r = c.get("/favicon.ico")  # the login page shows it too
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    assert r.content.startswith(b"<svg") and len(r.content) < 1024  # small, and no 404 on every page
    assert '<link rel="icon" href="/favicon.ico"' in c.get("/login").text
    login(c, "vera")
    for page in ("/", "/results", "/unit/SN-1", "/station/g1", "/charts"):
        assert '<link rel="icon" href="/favicon.ico"' in c.get(page).text


def test_a_units_calibration_is_exported_for_firmware(make_client: Callable[..., TestClient],
                                                      results_dir: Path) -> None:
    c = make_client("vera")
    record = load_record((results_dir / "SN-1" / "g1-run-2" / "calibration.json").read_text())
    for fmt, suffix in (("c-header", ".h"), ("json", ".json"), ("csv", ".csv")):
        r = c.get(f"/export/SN-1/g1-run-2?format={fmt}")
        assert r.status_code == 200, r.text
        assert r.headers["content-disposition"] == f'attachment; filename="SN-1{suffix}"'
        assert r.text == export(record, ExportFormat(fmt), __version__)  # the CLI's export, byte for byte
    assert c.get("/export/SN-1/g1-run-2?format=pdf").status_code == 400
    for path in ["/export/SN-1/no-such-run", "/export/SN-1/..%2F..", "/export/..%2Findex.sqlite/g1-run-2"]:
        assert c.get(path).status_code == 404, path


def test_a_start_naming_a_slot_the_station_has_not_is_refused_before_anything_is_built(
        make_client: Callable[..., TestClient], commands: Commands, monkeypatch: pytest.MonkeyPatch) -> None:
    import linecal.console.app as app_module

    seen: list[int] = []
    real = app_module.validate_batch

    def watched(serials: list[str], store: object) -> dict[str, object]:
        seen.append(len(serials))
        return real(serials, store)  # type: ignore[arg-type]

    monkeypatch.setattr(app_module, "validate_batch", watched)
    c = make_client("olga")
    for slot in ("20000000", "2", "-1", "1e3", "0x1", "9" * 5000):
        r = c.post("/api/station/g1/command", json={"command": "start", "serials": {slot: "SN-1"}}, headers=ACTION)
        assert r.status_code == 400 and "is not a slot of this station: it has slots 0-1" in r.json()["error"], slot
    assert seen == [] and commands.sent == []  # refused before any list of slots was made
    r = c.post("/api/station/g1/command", json={"command": "start", "serials": {"1": "SN-9"}}, headers=ACTION)
    assert r.status_code == 200 and seen == [2]
    assert commands.sent[-1][1]["serials"] == {"0": "", "1": "SN-9"}


def test_validation_takes_at_most_a_stations_slots_and_asks_the_index_once(
        make_client: Callable[..., TestClient]) -> None:
    c = make_client("vera")
    assert c.post("/api/validate", json={"serials": ["A"]}).status_code == 200  # the store is open from here on
    queries: list[str] = []
    c.app.state.store.get().db._db.set_trace_callback(queries.append)  # type: ignore[attr-defined]
    res = c.post("/api/validate", json={"serials": ["SN-1", "SN-2", "SN-3", "NEW-1", "", "bad serial"]}).json()
    assert [s["retest"] for s in res["slots"]] == [True, True, False, False, False, False]
    assert len([q for q in queries if q.lstrip().upper().startswith("SELECT")]) == 1
    r = c.post("/api/validate", json={"serials": [f"SN-{i}" for i in range(65)]})
    assert r.status_code == 400 and "at most 64" in r.json()["error"]
