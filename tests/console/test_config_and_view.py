"""The console's file and its refusal to serve a network without accounts or TLS; the line view from real
messages on a real bus, each taken for the station of the key it came on."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from linecal.cli import main
from linecal.console.config import check_exposure, is_loopback, load_console
from linecal.console.live import LineView
from shared.errors import ConfigError
from shared.records import Verdict
from shared.wire.keys import LineKeys
from shared.wire.messages import GimbalState, Pose, RunStarted, SlotInfo
from shared.wire.results import RunReport, UnitReport
from tests.console.conftest import LINE, console_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _write(tmp_path: Path, host: str, extra: str = "") -> Path:
    path = tmp_path / "console.toml"
    path.write_text(f'line = "{LINE}"\nhost = "{host}"\nport = 0\nresults_dir = "results"\n{extra}\n'
                    '[bus]\nconnect = ["tcp/127.0.0.1:1"]\n')
    return path


TLS = 'tls_cert_file = "console-https.pem"\ntls_key_file = "console-https.key"'


def test_off_loopback_without_tls_or_accounts_is_refused_in_one_line(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["console", "--config", str(_write(tmp_path, "0.0.0.0"))]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to serve the console on 0.0.0.0:0 over plain HTTP" in err
    assert "linecal deploy certs" in err and "127.0.0.1" in err  # and how to fix it
    assert main(["console", "--config", str(_write(tmp_path, "0.0.0.0", TLS))]) == 2
    err = capsys.readouterr().err
    assert "console-users.json does not exist" in err and "linecal console user add NAME --role engineer" in err


def test_exposure_rule(tmp_path: Path) -> None:
    tls = {"tls_cert_file": tmp_path / "c.pem", "tls_key_file": tmp_path / "c.key"}
    for host in ("0.0.0.0", "192.0.2.7", "::"):
        with pytest.raises(ConfigError, match="without accounts"):
            check_exposure(console_config(tmp_path, host=host, **tls), accounts=False)
        with pytest.raises(ConfigError, match="over plain HTTP"):
            check_exposure(console_config(tmp_path, host=host), accounts=True)
        check_exposure(console_config(tmp_path, host=host, **tls), accounts=True)
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        assert is_loopback(host)
        check_exposure(console_config(tmp_path, host=host), accounts=False)
    assert not is_loopback("no-such-host.invalid")  # cannot tell: treated as exposed


@pytest.mark.parametrize("old", ['token = "a-token-of-the-console-0123456789"', 'token_file = "/etc/linecal/token"',
                                 'user = "operator"\npassword = "password"'])
def test_a_shared_token_or_password_in_the_file_is_refused_saying_how_to_move_on(tmp_path: Path, old: str) -> None:
    with pytest.raises(ConfigError, match="no longer takes a shared token or password") as e:
        load_console(_write(tmp_path, "127.0.0.1", old))
    assert "linecal console user add NAME --role operator" in str(e.value) and "remove" in str(e.value)


def test_file_is_checked(tmp_path: Path) -> None:
    cfg = load_console(_write(tmp_path, "127.0.0.1"))
    assert cfg.results_dir == (tmp_path / "results").resolve()  # relative to the file
    assert cfg.users_file == (tmp_path / "console-users.json").resolve()  # beside the file by default
    assert cfg.audit_path == cfg.results_dir / "audit.sqlite"  # beside the results index by default
    assert not cfg.tls and load_console(_write(tmp_path, "127.0.0.1", TLS)).tls
    with pytest.raises(ConfigError, match="both tls_cert_file and tls_key_file"):
        load_console(_write(tmp_path, "127.0.0.1", 'tls_cert_file = "c.pem"'))
    with pytest.raises(ConfigError, match="names a station twice"):
        load_console(_write(tmp_path, "127.0.0.1", 'stations = ["g1", "g1"]'))
    with pytest.raises(ConfigError, match="is not a valid name"):
        load_console(_write(tmp_path, "127.0.0.1", 'stations = ["g 1"]'))
    with pytest.raises(ConfigError, match="lockout_after"):
        load_console(_write(tmp_path, "127.0.0.1", "[login]\nbackoff_after = 5\nlockout_after = 5"))
    with pytest.raises(ConfigError, match="colour is not a known key"):
        load_console(_write(tmp_path, "127.0.0.1", 'colour = "red"'))


def test_shipped_file_loads(tmp_path: Path) -> None:
    cfg = load_console(DEPLOY / "console.toml")
    assert cfg.host == "0.0.0.0" and cfg.tls  # it serves the line's network: TLS, and accounts
    assert cfg.users_file == Path("/etc/linecal/console-users.json")
    check_exposure(cfg, accounts=True)


def test_view_follows_states_liveliness_and_reports(client: Callable[[], zenoh.Session]) -> None:
    view = LineView(client(), LINE, slots_per_station=2)
    keys = LineKeys(LINE)
    pub = client()

    def wait(pred: Callable[[dict[str, object]], bool]) -> dict[str, object]:
        version = -1
        for _ in range(100):
            snap = view.snapshot()
            if pred(snap):
                return snap
            version = view.wait_change(version if version >= 0 else snap["version"], 0.2)  # type: ignore[arg-type]
        raise AssertionError(f"the view never got there: {view.snapshot()}")

    def card(snap: dict[str, object]) -> dict[str, object]:
        return next(s for s in snap["stations"] if s["station"] == "g7")  # type: ignore[attr-defined,no-any-return]

    token = pub.liveliness().declare_token(keys.station("g7", "alive"))
    wait(lambda s: any(c["station"] == "g7" and c["alive"] for c in s["stations"]))  # type: ignore[attr-defined]
    state = GimbalState(station="g7", run_id="g7-run-1", target=Pose(roll_deg=45), reported=Pose(roll_deg=40),
                        moving=True, step=3, steps=45, progress=0.1, phase="static", t_s=1.0)
    pub.put(keys.station("g7", "state"), state.model_dump_json())
    snap = wait(lambda s: card(s)["run_status"] == "running")
    assert card(snap)["state"]["reported"]["roll_deg"] == 40  # type: ignore[index]
    report = RunReport(station="g7", run_id="g7-run-1", status="fitted", serials=["A-1", "A-2"], units=[
        UnitReport(unit_serial="A-1", slot=0, verdict=Verdict.PASS),
        UnitReport(unit_serial="A-2", slot=1, verdict=Verdict.FAIL, failed_checks=["gyro.rotation_angle_x"])])
    pub.put(keys.solver_reports, report.model_dump_json())
    slots = card(wait(lambda s: card(s)["run_status"] == "filing"))["slots"]  # fitted, not yet stored
    assert [(x["serial"], x["verdict"]) for x in slots] == [("A-1", "PASS"), ("A-2", "FAIL")]  # type: ignore[attr-defined]
    filed = report.model_copy(update={"status": "filed", "units": [
        u.model_copy(update={"status": "filed", "ack": "stored"}) for u in report.units]})
    pub.put(keys.solver_reports, filed.model_dump_json())
    slots = card(wait(lambda s: card(s)["run_status"] == "done"))["slots"]
    assert [(x["serial"], x["verdict"], x["failed_checks"]) for x in slots] == [  # type: ignore[attr-defined]
        ("A-1", "PASS", []), ("A-2", "FAIL", ["gyro.rotation_angle_x"])]
    # a unit the results service refused is not shown with its verdict: it is not on file
    refused = RunReport(station="g7", run_id="g7-run-1", status="failed", reason="A-2 rejected", units=[
        filed.units[0], filed.units[1].model_copy(update={"status": "rejected", "ack": "rejected"})])
    pub.put(keys.solver_reports, refused.model_dump_json())
    slots = card(wait(lambda s: card(s)["run_status"] == "failed"))["slots"]
    assert [(x["serial"], x["verdict"]) for x in slots] == [("A-1", "PASS"), ("A-2", "ERROR")]  # type: ignore[attr-defined]
    view.batch_started("g7", {0: "B-1"}, "g7-run-2")
    aborted = RunReport(station="g7", run_id="g7-run-2", status="failed", serials=["B-1"],
                        reason="the station aborted the run: operator", aborted=True)
    pub.put(keys.solver_reports, aborted.model_dump_json())
    slots = card(wait(lambda s: card(s)["run_status"] == "aborted"))["slots"]
    assert [(x["serial"], x["verdict"]) for x in slots] == [("B-1", "ABORTED"), ("", "")]  # type: ignore[attr-defined]
    view.batch_started("g7", {0: "C-1"}, "g7-run-3")
    lost = RunReport(station="g7", run_id="g7-run-3", status="failed", serials=["C-1"], reason="samples lost")
    pub.put(keys.solver_reports, lost.model_dump_json())
    slots = card(wait(lambda s: card(s)["run_status"] == "failed"))["slots"]
    assert slots[0]["verdict"] == "ERROR" and slots[0]["reasons"] == ["samples lost"]  # type: ignore[index]
    pub.put(keys.solver_reports, json.dumps({"station": "g7"}))  # not a report: ignored, the view stays up
    token.undeclare()
    wait(lambda s: card(s)["alive"] is False)
    view.close()


def _waiter(view: LineView, sid: str) -> Callable[[Callable[[dict[str, Any]], bool]], dict[str, Any]]:
    def wait(pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
        version = view.snapshot()["version"]
        for _ in range(100):
            card: dict[str, Any] | None = next(
                (s for s in view.snapshot()["stations"] if s["station"] == sid), None)
            if card is not None and pred(card):
                return card
            version = view.wait_change(version, 0.2)
        raise AssertionError(f"the view never got there: {view.snapshot()}")
    return wait


def _started(sid: str, run_id: str, serials: dict[int, str]) -> RunStarted:
    return RunStarted(station=sid, line=LINE, run_id=run_id, started_at="2025-03-01T08:00:00+00:00",
                      routine_name="r", routine_hash="h", routine={}, software_version="0", segments_expected=1,
                      slots=[SlotInfo(slot=i, unit_serial=s, rate_hz=100.0) for i, s in serials.items()])


def test_a_batch_started_elsewhere_shows_its_serials_while_running_and_after_its_abort(
        client: Callable[[], zenoh.Session]) -> None:
    view = LineView(client(), LINE, ["g8"], slots_per_station=3)
    keys = LineKeys(LINE)
    pub = client()
    wait = _waiter(view, "g8")
    # a run started by `linecal command`: its event names the units (slot 1 empty), its state none
    pub.put(keys.station("g8", "events"), _started("g8", "g8-run-1", {0: "CMD-3A", 2: "CMD-3B"}).model_dump_json())
    state = GimbalState(station="g8", run_id="g8-run-1", target=Pose(), reported=Pose(), moving=True, step=0,
                        steps=45, progress=0.0, phase="static", t_s=0.0)
    pub.put(keys.station("g8", "state"), state.model_dump_json())
    card = wait(lambda c: c["run_status"] == "running" and c["slots"][0]["serial"] != "")
    assert [s["serial"] for s in card["slots"]] == ["CMD-3A", "", "CMD-3B"]
    pub.put(keys.station("g8", "events"), json.dumps({"type": "run_aborted", "run_id": "g8-run-1",
                                                      "ended_at": "2025-03-01T08:01:00+00:00", "reason": "x"}))
    pub.put(keys.station("g8", "state"), state.model_copy(update={"run_id": None}).model_dump_json())
    aborted = RunReport(station="g8", run_id="g8-run-1", status="failed", serials=["CMD-3A", "CMD-3B"],
                        reason="the station aborted the run: operator", aborted=True)
    pub.put(keys.solver_reports, aborted.model_dump_json())
    card = wait(lambda c: c["run_status"] == "aborted")
    assert [(s["serial"], s["verdict"]) for s in card["slots"]] == [("CMD-3A", "ABORTED"), ("", ""),
                                                                    ("CMD-3B", "ABORTED")]
    assert card["run_serials"] == ["CMD-3A", "CMD-3B"]
    view.close()


def test_a_report_names_the_units_of_a_run_the_console_did_not_see_start(
        client: Callable[[], zenoh.Session]) -> None:
    view = LineView(client(), LINE, ["g9"], slots_per_station=2)
    keys = LineKeys(LINE)
    pub = client()
    wait = _waiter(view, "g9")
    # every slot held a unit: the report's serials are the slots', in order
    full = RunReport(station="g9", run_id="g9-run-1", status="failed", serials=["CMD-1", "CMD-2"],
                     reason="station g9 left the bus mid-run")
    pub.put(keys.solver_reports, full.model_dump_json())
    card = wait(lambda c: c["run_status"] == "failed")
    assert [(s["serial"], s["verdict"]) for s in card["slots"]] == [("CMD-1", "ERROR"), ("CMD-2", "ERROR")]
    assert card["slots"][0]["reasons"] == ["station g9 left the bus mid-run"]
    # one unit in two slots: which slot is not known, so the card lists it beside the slots
    part = full.model_copy(update={"run_id": "g9-run-2", "serials": ["CMD-9"]})
    pub.put(keys.solver_reports, part.model_dump_json())
    card = wait(lambda c: c["run_id"] == "g9-run-2")
    assert [s["serial"] for s in card["slots"]] == ["", ""]  # the slots of g9-run-1 are not this run's
    assert card["run_serials"] == ["CMD-9"]
    view.close()


def _args(*argv: str) -> Any:
    from linecal.cli import build_parser

    return build_parser().parse_args(["console", *argv])


def test_shipped_file_runs_on_loopback_without_its_accounts_only_with_no_auth(tmp_path: Path) -> None:
    from linecal.console.cli import console_config

    shipped = str(DEPLOY / "console.toml")
    cfg, accounts = console_config(_args("--config", shipped, "--host", "127.0.0.1", "--no-auth", "--line", "demo"))
    assert cfg.host == "127.0.0.1" and accounts is None and cfg.line == "demo"
    assert cfg.bus.config_file == (DEPLOY / "zenoh-client.json5").resolve()  # beside the file it came from
    with pytest.raises(ConfigError, match=r"console-users\.json does not exist"):
        console_config(_args("--config", shipped, "--host", "127.0.0.1"))  # --host alone keeps the accounts
    with pytest.raises(ConfigError, match=r"--no-auth is refused on 0\.0\.0\.0"):
        console_config(_args("--config", shipped, "--no-auth"))  # the file's own host is not loopback
    with pytest.raises(ConfigError, match=r"--no-auth is refused on 192\.0\.2\.7"):
        console_config(_args("--config", shipped, "--host", "192.0.2.7", "--no-auth"))


def test_a_copied_file_names_its_missing_zenoh_file_and_takes_one_given(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from linecal.console.cli import console_config

    copy = tmp_path / "console.toml"
    copy.write_text((DEPLOY / "console.toml").read_text())
    assert main(["console", "--config", str(copy), "--host", "127.0.0.1", "--no-auth"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'zenoh-client.json5'} does not exist" in err and "--zenoh-config" in err
    given = DEPLOY / "zenoh-client.json5"
    cfg, _ = console_config(_args("--config", str(copy), "--host", "::1", "--no-auth", "--zenoh-config", str(given)))
    assert cfg.bus.config_file == given.resolve() and cfg.host == "::1"


def _state(sid: str, run_id: str | None = None) -> str:
    return GimbalState(station=sid, run_id=run_id, target=Pose(), reported=Pose(), moving=False, step=0, steps=45,
                       progress=0.0, phase="idle" if run_id is None else "static", t_s=0.0).model_dump_json()


def test_a_station_is_the_key_it_speaks_on_and_only_the_lines_stations_count(
        client: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture) -> None:
    view = LineView(client(), LINE, ["g1", "g2"], slots_per_station=2)
    keys = LineKeys(LINE)
    pub = client()
    wait = _waiter(view, "g1")
    # g1 publishes a state naming g2 (a fake run on g2's card), then states naming 50 stations nobody has
    pub.put(keys.station("g1", "state"), _state("g2", "g2-run-fake"))
    for i in range(50):
        pub.put(keys.station("g1", "state"), _state(f"phantom-{i}", f"phantom-{i}-run"))
    pub.put(keys.station("g1", "state"), _state("g1\nINFO forged line", "x"))
    pub.put(keys.station("g1", "events"), _started("g2", "g2-run-fake", {0: "FAKE-1"}).model_dump_json())
    pub.put(keys.station("g9", "state"), _state("g9", "g9-run-1"))  # not a station of this line
    token = pub.liveliness().declare_token(keys.station("g9", "alive"))
    pub.put(keys.station("g1", "state"), _state("g1", "g1-run-1"))  # g1 about itself: taken
    card = wait(lambda c: c["run_id"] == "g1-run-1")
    snap = view.snapshot()
    assert [s["station"] for s in snap["stations"]] == ["g1", "g2"]
    g2 = next(s for s in snap["stations"] if s["station"] == "g2")
    assert g2["run_id"] is None and g2["state"] is None and g2["run_status"] == "idle"
    assert card["run_status"] == "running" and view.dropped >= 53
    dropped = [m for m in caplog.messages if "dropped a" in m]
    assert any("names station 'g2'" in m or "names station g2" in m for m in dropped)
    assert not [m for m in caplog.messages if "\n" in m]  # the forged name is escaped
    token.undeclare()
    view.close()


def test_without_a_station_list_the_key_wins_and_the_count_is_bounded(
        client: Callable[[], zenoh.Session], monkeypatch: pytest.MonkeyPatch) -> None:
    import linecal.console.live as live

    monkeypatch.setattr(live, "MAX_STATIONS", 3)
    view = LineView(client(), LINE, None, slots_per_station=2)
    keys = LineKeys(LINE)
    pub = client()
    pub.put(keys.station("s1", "state"), _state("s2", "s2-run-fake"))  # names another: dropped
    for sid in ("s1", "s2", "s3", "s4", "s5"):
        pub.put(keys.station(sid, "state"), _state(sid))
    pub.put(keys.station("s1", "state"), _state("s1", "s1-run-1"))
    _waiter(view, "s1")(lambda c: c["run_id"] == "s1-run-1")
    assert [s["station"] for s in view.snapshot()["stations"]] == ["s1", "s2", "s3"]
    s2 = next(s for s in view.snapshot()["stations"] if s["station"] == "s2")
    assert s2["run_id"] is None
    view.close()
