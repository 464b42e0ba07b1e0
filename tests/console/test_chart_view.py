"""The control charts' JSON endpoints on the small results store of conftest.py (no bus: the routes alone behind
Starlette's client), and the yield by hour they carry."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
from starlette.applications import Starlette
from starlette.testclient import TestClient

from linecal.console.chart_view import chart_routes
from linecal.console.config import ControlCharts
from linecal.console.queries import StoreAccess, yields_by_hour
from services.results.store import IndexRow

NOW = datetime(2025, 3, 2, 10, 30, tzinfo=UTC)


def client(results_dir: Path, **cfg: object) -> Iterator[TestClient]:
    store = StoreAccess(results_dir)
    with TestClient(Starlette(routes=chart_routes(store, ControlCharts(**cfg), lambda: NOW))) as c:  # type: ignore[arg-type]
        yield c
    store.close()


@pytest.fixture
def charts(results_dir: Path) -> Iterator[TestClient]:
    yield from client(results_dir, yield_hours=3, baseline_runs=5)


def test_every_station_on_file_has_its_charts_and_its_yield_by_hour(charts: TestClient) -> None:
    doc = charts.get("/api/control").json()
    assert doc["stations"] == [{"station": "g1", "runs": 2, "flags": []},  # SN-2 and SN-3 are one run of g2
                               {"station": "g2", "runs": 1, "flags": []}]  # the overview: no charts
    assert doc["baseline_runs"] == 5 and doc["rules"]["4"] == "8 in a row on one side" and doc["d2"] == 1.128
    hourly = doc["yield_by_hour"]
    assert [h["hour"] for h in hourly["line"]] == ["2025-03-02T08:00Z", "2025-03-02T09:00Z", "2025-03-02T10:00Z"]
    assert [(h["passed"], h["total"]) for h in hourly["line"]] == [(0, 0), (1, 1), (1, 1)]  # 09:00 g1, 10:00 g2
    assert hourly["line"][0]["yield"] is None and hourly["line"][1]["yield"] == 1.0
    assert sorted(hourly["station"]) == ["g1", "g2"]  # the records of 1 and 3 March are outside the 3 hours


def test_one_stations_charts_and_the_flags_alone(charts: TestClient) -> None:
    doc = charts.get("/api/control?station=g1").json()
    [g1] = doc["stations"]
    assert g1["station"] == "g1" and list(doc["yield_by_hour"]["station"]) == ["g1"]
    assert g1["runs"] == 2 and g1["charts"] == []  # conftest.py's records carry no rig checks
    assert charts.get("/api/control?station=g9").json()["stations"] == []
    r = charts.get("/api/control?station=a/b")
    assert r.status_code == 400 and "station id" in r.json()["error"]
    assert charts.get("/api/control/flags").json() == {"stations": [{"station": "g1", "runs": 2, "flags": []},
                                                                    {"station": "g2", "runs": 1, "flags": []}]}


def test_before_the_results_directory_exists_nothing_is_on_file(tmp_path: Path) -> None:
    for c in client(tmp_path / "not-yet"):
        assert c.get("/api/control/flags").json() == {"stations": []}
        doc = c.get("/api/control").json()
        assert doc["stations"] == [] and doc["yield_by_hour"]["station"] == {}
        assert len(doc["yield_by_hour"]["line"]) == 24  # the shipped hours, with no calibration in them


def test_the_yield_of_an_hour_counts_each_calibration_in_the_hour_it_ended_in_utc() -> None:
    rows = [IndexRow("A", "r1", "g1", "l", "PASS", "2025-03-02T10:59:59+00:00", "A/r1"),
            IndexRow("B", "r1", "g1", "l", "FAIL", "2025-03-02T12:05:00+02:00", "B/r1"),  # 10:05 UTC
            IndexRow("C", "r2", "g2", "l", "PASS", "2025-03-02T09:00:00", "C/r2"),  # no offset: UTC
            IndexRow("D", "r3", "g2", "l", "PASS", "2025-03-02T11:00:00+00:00", "D/r3")]  # after now's hour
    got = yields_by_hour(rows, NOW, 2)
    assert got["line"] == [{"hour": "2025-03-02T09:00Z", "passed": 1, "total": 1, "yield": 1.0},
                           {"hour": "2025-03-02T10:00Z", "passed": 1, "total": 2, "yield": 0.5}]
    assert [h["total"] for h in got["station"]["g1"]] == [0, 2] and [h["total"] for h in got["station"]["g2"]] == [1, 0]
