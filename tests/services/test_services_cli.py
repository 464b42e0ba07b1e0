"""``linecal results`` look-ups as a new user types them: mistyped paths, the line name, readable output."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from linecal.cli import main
from services.results.record_text import with_sd
from services.results.service import ResultsConfig, ResultsService
from services.results.store import ResultStore
from shared.records import LimitCheck, Verdict
from tests.services.results.units import store_request


def _stored(out: Path, *serials: str, station: str = "g1") -> None:
    store = ResultStore(out)
    for i, serial in enumerate(serials):
        req = store_request(serial, run_id=f"{station}-run-{i}", seed=i)
        store.store(req.record.model_copy(update={"station": station}), {k: v.encode() for k, v in req.files.items()})
    store.close()


def test_list_of_a_mistyped_directory_is_an_error_not_an_empty_folder(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["results", "list", "--out", str(tmp_path / "reslts")]) == 2
    err = capsys.readouterr().err.strip()
    assert "is not a results directory" in err and "\n" not in err
    assert not (tmp_path / "reslts").exists()


def test_list_columns_stay_apart(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _stored(tmp_path, "IMU-" + "9" * 30, "U2", station="a-station-with-a-long-name")
    assert main(["results", "list", "--out", str(tmp_path)]) == 0
    header, *rows, total = capsys.readouterr().out.strip().splitlines()
    assert total.startswith("2 calibration(s)")
    starts = [m.start() for m in re.finditer(r"\S+", header)]
    for row in rows:
        cells = re.split(r"\s{2,}", row)
        assert len(cells) == 7, row  # unit, verdict, station, line, ended, run, path: never run together
        assert [row.index(c, s) for c, s in zip(cells, starts, strict=True)] == starts


def test_show_gives_uncertainties_and_the_record_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    req = store_request("U1", run_id="g1-run-0")
    checks = [LimitCheck(name="rms_max", value=0.5, high=0.05, passed=False, unit="m/s^2"),
              LimitCheck(name="gain_sd", value=None, passed=None, detail="no sd")]
    accel = req.record.accel.model_copy(update={"checks": checks})
    store = ResultStore(tmp_path)
    store.store(req.record.model_copy(update={"accel": accel}), {k: v.encode() for k, v in req.files.items()})
    store.close()
    assert main(["results", "show", "U1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "failed rms_max: 0.5 outside ..0.05 m/s^2" in out and "not checked gain_sd: no sd" in out
    assert f"record: {tmp_path / 'U1' / 'g1-run-0' / 'calibration.json'}" in out
    assert "gain [0.0006 ± 2e-07" in out and "bias [0.1 ± 0.002" in out and "(± U, k = 2)" in out
    assert not re.search(r"\d{9,}", out)  # no 16-digit floats


def test_a_number_is_shown_to_its_uncertainty() -> None:
    assert with_sd(5.99123456e-4, 1.234e-7) == "0.00059912 ± 1.2e-07"
    assert with_sd(9.80665, 0.0123) == "9.807 ± 0.012"
    assert with_sd(1.5, None) == "1.5 (sd n/a)"
    assert with_sd(None, 0.1) == "n/a"


def test_show_over_the_bus_finds_the_unit_on_any_line(tmp_path: Path, router: str,
                                                      client: Callable[[], zenoh.Session],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    _stored(tmp_path / "out", "U1")
    service = ResultsService(client(), ResultsConfig(line="line-a", out=tmp_path / "out", plots=False))
    try:
        assert main(["results", "show", "U1", "--connect", router]) == 0  # no --line: every line is asked
        out = capsys.readouterr().out
        assert "unit U1: PASS" in out and "record: " in out
        assert main(["results", "show", "U9", "--connect", router]) == 2
        assert "no calibration of unit 'U9' is stored on line 'line-a'" in capsys.readouterr().err
        assert main(["results", "show", "U1", "--connect", router, "--line", "line-b"]) == 3  # no answer
        assert "no results service of line 'line-b' answered" in capsys.readouterr().err
    finally:
        service.close()


@pytest.mark.parametrize("serial", ["../x", "IMU 0044", "abc\n"], ids=repr)
def test_show_refuses_a_serial_outside_the_rule(tmp_path: Path, serial: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["results", "show", serial, "--out", str(tmp_path)]) == 2
    assert "not a valid unit serial" in capsys.readouterr().err


def test_router_configuration_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "router.json5"
    bad.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] ')
    assert main(["router", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"linecal router: cannot start the router from {bad}") and "\n" not in err
    assert ".rs:" not in err


def _unit_failed(out: Path) -> None:
    """A FAIL record whose sensors all pass: a unit-level check failed, another could not be made."""
    req = store_request("U9", run_id="g1-run-9")
    checks = [LimitCheck(name="segment_time", value=3.25, low=0.0, high=1.5, passed=False, unit="s"),
              LimitCheck(name="sample_period", value=0.0039, low=0.0038, high=0.0040, passed=True, unit="s"),
              LimitCheck(name="pose_angle_tilt", value=None, passed=None, unit="deg", detail="no accelerometer fit")]
    store = ResultStore(out)
    store.store(req.record.model_copy(update={"checks": checks, "verdict": Verdict.FAIL}),
                {k: v.encode() for k, v in req.files.items()})
    store.close()


def test_show_names_a_failed_unit_check_when_every_sensor_passed(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    _unit_failed(tmp_path)
    assert main(["results", "show", "U9", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "U9: FAIL" in out and "failed checks: unit.segment_time\n" in out
    assert "failed unit.segment_time: 3.25 outside 0..1.5 s" in out
    assert "not checked unit.pose_angle_tilt: no accelerometer fit" in out
    assert "sample_period" not in out  # a passed check is not listed


def test_no_results_service_and_no_solver_are_no_answer(capsys: pytest.CaptureFixture[str]) -> None:
    # nothing listens on port 1: the router cannot be reached, which is no answer (3), not bad input (2)
    assert main(["results", "show", "U1", "--connect", "tcp/127.0.0.1:1"]) == 3
    err = capsys.readouterr().err.strip()
    assert err == "linecal results: cannot reach the router at tcp/127.0.0.1:1: is it running?"
    assert main(["solver", "--status", "--connect", "tcp/127.0.0.1:1"]) == 3
    assert "cannot reach the router at tcp/127.0.0.1:1" in capsys.readouterr().err


def test_a_results_service_that_does_not_answer_is_no_answer(router: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["results", "show", "U1", "--connect", router, "--line", "nobody"]) == 3
    assert "no results service of line 'nobody' answered" in capsys.readouterr().err
    assert main(["solver", "--status", "--connect", router, "--line", "nobody"]) == 3
    assert "no solver of line 'nobody' answered" in capsys.readouterr().err


def test_a_bare_results_prints_usage_and_starts_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("services.cli._serve", lambda *_: pytest.fail("a service was started"))
    assert main(["results"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: linecal results") and "give an ACTION" in err
    assert main(["results", "--connect", "tcp/127.0.0.1:1"]) == 2  # where to file is still not said
    capsys.readouterr()
    assert list(tmp_path.iterdir()) == []


def test_help_says_what_solver_and_router_do_without_a_file(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd, says in (("solver", "built-in defaults"), ("router", "tcp/0.0.0.0:7447 and writes nothing"),
                      ("results", "bare `linecal results` starts nothing")):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        assert says in " ".join(capsys.readouterr().out.split())


def test_report_into_a_folder_and_where_it_went(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    _unit_failed(tmp_path / "res")
    folder = tmp_path / "reports"
    folder.mkdir()
    assert main(["results", "report", "U9", "--out", str(tmp_path / "res"), "--to", str(folder)]) == 0
    page = folder / "U9-g1-run-9.html"
    assert f"written to {page}" in capsys.readouterr().out
    assert page.stat().st_mode & 0o777 == 0o644 & ~_umask()
    monkeypatch.chdir(tmp_path)
    assert main(["results", "report", "U9", "--out", str(tmp_path / "res")]) == 0
    assert f"written to {tmp_path / 'U9-g1-run-9.html'}" in capsys.readouterr().out


def _umask() -> int:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    return mask
