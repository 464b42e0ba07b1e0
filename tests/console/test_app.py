"""The console's application against a real results store and a real line view: credentials, path safety,
search and CSV export, batch validation, station commands."""

from __future__ import annotations

import base64
import csv
import io
from collections.abc import Callable
from pathlib import Path

import pytest
from starlette.testclient import TestClient

from linecal import __version__
from linecal.console.live import LineView
from services.results.export import ExportFormat, export
from shared.records import load_record
from tests.console.conftest import TOKEN, Commands

ACTION = {"X-Linecal-Console": "1"}


def test_without_credentials_on_loopback_everything_is_open(make_client: Callable[..., TestClient]) -> None:
    c = make_client()
    assert c.get("/api/line").status_code == 200
    assert c.get("/").status_code == 200 and "linecal console" in c.get("/").text


@pytest.mark.parametrize("path", ["/", "/api/line", "/api/results", "/api/results.csv", "/static/line.js",
                                  "/files/SN-1/g1-run-2/calibration.json", "/api/unit/SN-1", "/api/events",
                                  "/export/SN-1/g1-run-2?format=c-header"])
def test_token_is_required_on_every_route(make_client: Callable[..., TestClient], path: str) -> None:
    c = make_client(token=TOKEN)
    assert c.get(path).status_code == 401
    assert c.get(path, headers={"Authorization": f"Bearer {TOKEN}x"}).status_code == 401
    assert c.get(path, headers={"Authorization": f"Bearer {TOKEN[:-1]}"}).status_code == 401
    if path != "/api/events":  # an endless stream; its refusal is what matters
        assert c.get(path, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200


def test_token_in_the_url_once_becomes_a_cookie(make_client: Callable[..., TestClient]) -> None:
    c = make_client(token=TOKEN)
    r = c.get(f"/results?token={TOKEN}&verdict=PASS", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/results?verdict=PASS"  # the token leaves the URL
    assert "httponly" in r.headers["set-cookie"].lower()
    assert c.get("/api/line").status_code == 200  # the cookie now authenticates
    c.cookies.clear()
    assert c.get("/api/line").status_code == 401
    assert c.get("/api/line?token=wrong-token-wrong-token", follow_redirects=False).status_code == 401


def test_basic_credentials(make_client: Callable[..., TestClient]) -> None:
    c = make_client(user="operator", password="line-a-secret")

    def basic(user: str, password: str) -> dict[str, str]:
        return {"Authorization": "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode()}

    r = c.get("/api/line")
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Basic")
    assert c.get("/api/line", headers=basic("operator", "line-a-secret")).status_code == 200
    assert c.get("/api/line", headers=basic("operator", "line-a-secreT")).status_code == 401
    assert c.get("/api/line", headers=basic("operatoR", "line-a-secret")).status_code == 401
    assert c.get("/api/line", headers={"Authorization": "Basic !!!"}).status_code == 401


def test_file_routes_serve_only_files_of_a_unit_directory(make_client: Callable[..., TestClient], results_dir: Path,
                                                          tmp_path: Path) -> None:
    c = make_client()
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
    c = make_client()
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
    data = make_client().get("/api/results").json()
    assert data["yield"]["station"] == [{"key": "g1", "passed": 1, "total": 2, "yield": 0.5},
                                        {"key": "g2", "passed": 1, "total": 2, "yield": 0.5}]
    assert [(d["key"], d["passed"], d["total"]) for d in data["yield"]["day"]] == [
        ("2025-03-01", 0, 1), ("2025-03-02", 2, 2), ("2025-03-03", 0, 1)]


def test_validation_endpoint(make_client: Callable[..., TestClient]) -> None:
    c = make_client()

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
    c = make_client()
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
    assert commands.sent == [("g1", {"command": "start", "serials": {"0": "NEW-1", "1": ""}})]
    card = view.snapshot()["stations"][0]
    assert card["run_status"] == "starting" and card["run_id"] == "g1-run-3"
    assert [s["serial"] for s in card["slots"]] == ["NEW-1", ""]
    commands.reply = {"accepted": False, "reason": "busy", "run_id": ""}
    c.post(url, json={"command": "start", "serials": {"0": "NEW-9"}}, headers=ACTION)
    assert [s["serial"] for s in view.snapshot()["stations"][0]["slots"]] == ["NEW-1", ""]  # a refusal changes nothing
    jog = {"command": "jog", "pan_deg": 10, "roll_deg": 0, "tilt_deg": -5}
    assert c.post(url, json=jog, headers=ACTION).status_code == 200
    assert commands.sent[-1] == ("g1", jog)


def test_unit_history_latest_first(make_client: Callable[..., TestClient]) -> None:
    c = make_client()
    data = c.get("/api/unit/SN-1").json()
    assert [h["row"]["run_id"] for h in data["history"]] == ["g1-run-2", "g1-run-1"]
    latest = data["history"][0]
    assert latest["record"]["verdict"] == "PASS" and "accel.png" in latest["files"]
    assert "calibration.json" in latest["files"] and "accelMagData.csv" in latest["files"]
    assert c.get("/api/unit/NOBODY").status_code == 404
    assert c.get("/api/unit/..").status_code == 404


def test_event_stream_sends_the_line_snapshot(results_dir: Path, view: LineView, commands: Commands) -> None:
    import json
    import threading

    from linecal.console.app import create_app
    from tests.console.conftest import console_config

    stopping = threading.Event()
    with TestClient(create_app(console_config(results_dir), view, commands, stopping)) as c, \
            c.stream("GET", "/api/events") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for text in r.iter_lines():
            if text.startswith("data: "):
                snap = json.loads(text[6:])
                break
        stopping.set()  # the stream ends at its next look
    assert snap["line"] == "test-line" and [s["station"] for s in snap["stations"]] == ["g1"]
    assert snap["solver"] == {"alive": False, "workers": []}


def test_favicon_is_an_svg_behind_the_credentials(make_client: Callable[..., TestClient]) -> None:
    c = make_client(token=TOKEN)
    assert c.get("/favicon.ico").status_code == 401
    r = c.get("/favicon.ico", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    assert r.content.startswith(b"<svg") and len(r.content) < 1024  # small, and no 404 on every page
    for page in ("/", "/results", "/unit/SN-1", "/station/g1"):
        assert '<link rel="icon" href="/favicon.ico"' in c.get(page, headers={"Authorization": f"Bearer {TOKEN}"}).text


def test_a_units_calibration_is_exported_for_firmware(make_client: Callable[..., TestClient],
                                                      results_dir: Path) -> None:
    c = make_client()
    record = load_record((results_dir / "SN-1" / "g1-run-2" / "calibration.json").read_text())
    for fmt, suffix in (("c-header", ".h"), ("json", ".json"), ("csv", ".csv")):
        r = c.get(f"/export/SN-1/g1-run-2?format={fmt}")
        assert r.status_code == 200, r.text
        assert r.headers["content-disposition"] == f'attachment; filename="SN-1{suffix}"'
        assert r.text == export(record, ExportFormat(fmt), __version__)  # the CLI's export, byte for byte
    assert c.get("/export/SN-1/g1-run-2?format=pdf").status_code == 400
    for path in ["/export/SN-1/no-such-run", "/export/SN-1/..%2F..", "/export/..%2Findex.sqlite/g1-run-2"]:
        assert c.get(path).status_code == 404, path
