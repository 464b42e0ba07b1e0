"""Every configuration file that ships in deploy/ parses and validates."""

from __future__ import annotations

import configparser
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import zenoh

from linecal.console.config import load_console
from services.results.service import ResultsConfig
from services.solver.service import SolverConfig
from shared.fileconfig import load_toml
from shared.product import load_product
from stations.config import load_station
from stations.gimbal import GimbalConfig
from stations.routine import check_routine, load_routine
from tests.deploy.procs import DEPLOY


def test_station_files() -> None:
    for name in ("station.toml", "station-sim.toml"):
        cfg = load_station(DEPLOY / name)
        assert check_routine(cfg.routine(), cfg.gimbal).problems == []
        assert cfg.product_file is not None and load_product(cfg.product_file).name
    real = load_station(DEPLOY / "station.toml")
    assert real.simulator is None
    assert real.retention.dir == Path("/var/lib/linecal/station-retention")  # a station started again holds its runs


def test_service_files() -> None:
    solver = load_toml(DEPLOY / "solver.toml", SolverConfig, ("spool", "product_file"))
    assert solver.fit.accel_field == 9.81 and solver.product_file is not None
    assert load_product(solver.product_file).gyro.gain_window().low is not None
    results = load_toml(DEPLOY / "results.toml", ResultsConfig, ("out",))
    assert results.plots
    console = load_console(DEPLOY / "console.toml")
    # each on its own port, on loopback until the plant's Prometheus elsewhere needs it opened
    metrics = [solver.metrics, results.metrics, console.metrics]
    assert all(m.enabled and m.host == "127.0.0.1" for m in metrics)
    assert len({m.port for m in metrics} | {console.port}) == 4


@pytest.mark.parametrize("name", ["router.json5", "zenoh-client.json5"])
def test_zenoh_files(name: str) -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / name))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_routine_file_is_the_default_routine() -> None:
    from stations.routine import default_routine

    shipped = load_routine(DEPLOY / "routine.toml")
    assert shipped.digest() == default_routine().model_copy(update={"description": shipped.description}).digest()
    assert check_routine(shipped, GimbalConfig()).problems == []


def test_maestro_settings_match_the_report() -> None:
    root = ET.parse(DEPLOY / "maestro_settings.txt").getroot()
    assert root.tag == "UscSettings"
    assert root.findtext("SerialMode") == "USB_DUAL_PORT"
    ch = root.find("Channels").findall("Channel")  # type: ignore[union-attr]
    limits = [(int(c.get("min", 0)), int(c.get("max", 0))) for c in ch[:3]]
    assert limits == [(1248 * 4, 1744 * 4), (1248 * 4, 1744 * 4), (496 * 4, 2544 * 4)]  # quarter-microseconds


def test_systemd_units() -> None:
    units = sorted((DEPLOY / "systemd").glob("*.service"))
    assert [u.name for u in units] == ["linecal-console.service", "linecal-results.service",
                                       "linecal-router.service", "linecal-solver.service",
                                       "linecal-station.service"]
    for u in units:
        cp = configparser.ConfigParser()
        cp.read(u)
        svc = cp["Service"]
        assert svc["Restart"] == "on-failure" and svc["User"] == "linecal"
        assert svc["StandardOutput"] == "journal"
        assert Path(svc["ExecStart"].split()[0]).name == "linecal"
    station = configparser.ConfigParser()
    station.read(DEPLOY / "systemd" / "linecal-station.service")
    assert "dialout" in station["Service"]["SupplementaryGroups"]


def test_the_designed_routine_runs_within_30_s_at_the_products_accuracy(capsys: pytest.CaptureFixture[str]) -> None:
    """``deploy/routine-30s.toml`` on the simulated station: the verification included, within 30 s; every
    parameter's U = 2u within its ceiling (ratio u / ceiling at most 0.5), nothing refused or poorly excited."""
    from linecal.cli import main

    code = main(["routine", "check", str(DEPLOY / "routine-30s.toml"), "--config", str(DEPLOY / "station-sim.toml"),
                 "--product", str(DEPLOY.parent / "shared" / "products" / "sim-imu.toml"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["problems"] == [] and doc["refused"] == {} and doc["excitation"] == []
    assert doc["cycle_s"] <= 30 and doc["verify_poses"] == 4
    assert doc["worst"]["ratio"] <= 0.5
