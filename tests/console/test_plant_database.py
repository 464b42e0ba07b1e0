"""The console of one line on the plant's record database: its search finds units tested on every line (and on
one, by its line filter), a unit passed on another line is a retest here, another line's record and files are
served from where that line filed them, and the console's audit rows go to its line's trail in the database."""

from __future__ import annotations

from pathlib import Path

from starlette.testclient import TestClient

from linecal.console.app import create_app
from linecal.console.live import LineView
from linecal.console.trail import ConsoleAudit
from services.results.store import ResultStore
from shared.records import Verdict
from tests.console.conftest import BASE_URL, LINE, Commands, console_config, login, make_accounts
from tests.services.results.units import store_request

#: (line, serial, run id, verdict): SN-5 failed here, then passed on the other line.
RUNS = ((LINE, "SN-5", "g1-run-1", Verdict.FAIL), ("line-b", "SN-5", "gb-run-1", Verdict.PASS),
        ("line-b", "SN-6", "gb-run-2", Verdict.FAIL))


def _file(url: str, tmp_path: Path) -> None:
    for line, serial, run_id, verdict in RUNS:
        with ResultStore(tmp_path / line, database=url, line=line) as store:
            req = store_request(serial, run_id)
            record = req.record.model_copy(update={"line": line, "verdict": verdict})
            store.store(record, {n: t.encode() for n, t in req.files.items()})


def test_the_search_and_the_retest_check_see_every_line_and_the_audit_goes_to_the_database(
        postgres_url: str, tmp_path: Path, view: LineView) -> None:
    _file(postgres_url, tmp_path)
    cfg = console_config(tmp_path / LINE, database=postgres_url)
    trail = cfg.audit_trail()
    try:
        app = create_app(cfg, view, Commands(), audit=ConsoleAudit(trail), accounts=make_accounts())
        with TestClient(app, base_url=BASE_URL) as c:
            assert login(c, "emil").status_code == 303
            rows = c.get("/api/results").json()["rows"]
            assert sorted((r["line"], r["unit_serial"]) for r in rows) == [("line-b", "SN-5"), ("line-b", "SN-6"),
                                                                            (LINE, "SN-5")]
            assert [r["run_id"] for r in c.get("/api/results", params={"line": "line-b"}).json()["rows"]] == [
                "gb-run-2", "gb-run-1"]
            slots = c.post("/api/validate", json={"serials": ["SN-5", "SN-6"]},
                           headers={"X-Linecal-Console": "1"}).json()["slots"]
            assert [s["retest"] for s in slots] == [True, False]  # SN-5 passed on line B
            unit = c.get("/api/unit/SN-5").json()["history"]
            assert [h["row"]["line"] for h in unit] == ["line-b", LINE]
            served = c.get("/files/SN-5/gb-run-1/calibration.json")
            assert served.status_code == 200 and '"run_id": "gb-run-1"' in served.text
            assert c.get("/api/results.csv").status_code == 200
        rows = trail.entries(action="export")
        assert [r.target for r in rows] == ["results.csv"] and trail.verify().ok
        assert not (tmp_path / LINE / "audit.sqlite").exists()
    finally:
        trail.close()
