"""The secure line for real: router, solver, results service and stations as processes, each with the files
``linecal deploy certs`` generated (TLS with client certificates, a password per identity, default-deny
access control). A run is filed; a client without the line's credentials cannot connect; a station cannot
publish under another station's keys (nothing of it is filed); only the solver's credentials may store a
record (a station's forged record is denied)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from linecal.cli import main
from services.results.store import RECORD_FILE
from shared.wire.keys import LineKeys
from shared.wire.results import StoreAck
from tests.deploy.procs import Proc
from tests.faults.line import Line, Outcome
from tests.services.results.units import store_request

Record = Callable[[Outcome], Outcome]
LINE = "line-a"
KEYS = LineKeys(LINE)
#: A refused session fails on this connect timeout (an accepted one opens well within it).
REFUSED_MS = 3000


def _secure(line: Line, creds: Path) -> str:
    """Point the copied deploy files at the generated ones; the router's TLS endpoint."""
    endpoint = f"tls/localhost:{line.port}"
    for name, who in (("solver.toml", "solver"), ("results.toml", "results")):
        path = line.deploy / name
        text = path.read_text().replace(f'"tcp/127.0.0.1:{line.port}"', f'"{endpoint}"')
        path.write_text(text.replace('config_file = "zenoh-client.json5"',
                                     f'config_file = "{creds / f"client-{who}.json5"}"'))
    return endpoint


def _client(creds: Path, who: str, endpoint: str) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(creds / f"client-{who}.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", json.dumps(REFUSED_MS))
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))
    return conf


def _station(line: Line, creds: Path, name: str, identity: str, endpoint: str, seed: int) -> Proc:
    """A simulated station ``name`` on the bus as ``identity`` (its own, or another station's credentials)."""
    proc = line.station(name, seed)
    path = Path(proc.args[proc.args.index("--config") + 1])
    proc.kill9()  # started only to write its file; it is started again below with the credentials
    line.stations[name].remove(proc)
    text = path.read_text().replace(f'connect = ["tcp/127.0.0.1:{line.port}"]',
                                    f'connect = ["{endpoint}"]\nconfig_file = "{creds / f"client-{identity}.json5"}"')
    if identity != name:  # a forger: no solver hears its run, so no fit comes back to verify; it waits 20 s for one
        routine = path.parent / f"routine-{name}.toml"
        routine.write_text((path.parent / "routine.toml").read_text().replace("fit_wait_s = 300", "fit_wait_s = 20"))
        assert 'routine_file = "routine.toml"' in text
        text = text.replace('routine_file = "routine.toml"', f'routine_file = "{routine.name}"')
    path.write_text(text)
    again = line.restart(proc)
    line.stations[name] = [again]
    return again


def _store_as(creds: Path, who: str, endpoint: str, serial: str) -> list[str]:
    """A store request for ``serial`` sent with ``who``'s credentials; the answers it got."""
    session = zenoh.open(_client(creds, who, endpoint))
    answers: list[str] = []
    try:
        payload = store_request(serial).model_dump_json().encode()
        for _ in range(3):  # a first query may leave before the results queryable is known
            for reply in session.get(KEYS.results_store, payload=payload, timeout=10.0):
                if reply.ok is not None:
                    answers.append(StoreAck.model_validate_json(reply.ok.payload.to_bytes()).status)
                elif reply.err is not None:
                    answers.append("error: " + reply.err.payload.to_string())
            if answers:
                break
    finally:
        session.close()
    return answers


def test_the_secure_line_as_processes(line: Line, record: Record, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    creds = tmp_path / "secure"
    assert main(["deploy", "certs", "--line", LINE, "--stations", "sim-01,sim-02", "--out", str(creds),
                 "--host", "localhost", "--port", str(line.port)]) == 0
    capsys.readouterr()
    endpoint = _secure(line, creds)
    line.router = line._start(Proc("router", "--config", str(creds / "router.json5"), "--listen",
                                   f"tls/127.0.0.1:{line.port}", name="router"))
    line.router.wait_for("router ready")
    line.start_results(wait=False)
    line.start_solver(wait=False)
    assert line.results is not None and line.solver is not None
    line.results.wait_for("results service ready")
    line.solver.wait_for(r"solver \S+ ready")

    honest = _station(line, creds, "sim-01", "sim-01", endpoint, 1)
    # sim-01's credentials running a station named sim-02: every put under sim-02's keys is denied
    forger = _station(line, creds, "sim-02", "sim-01", endpoint, 2)

    # a client without the line's credentials cannot connect
    impostors = {"plain tcp": _client(creds, "console", endpoint.replace("tls/", "tcp/"))}
    no_password = _client(creds, "console", endpoint)
    no_password.insert_json5("transport/auth/usrpwd", json.dumps({}))
    impostors["no password"] = no_password
    no_certificate = _client(creds, "console", endpoint)
    for key in ("connect_private_key_base64", "connect_certificate_base64"):
        no_certificate.insert_json5(f"transport/link/tls/{key}", "null")
    impostors["no client certificate"] = no_certificate
    wrong_password = _client(creds, "sim-01", endpoint)
    wrong_password.insert_json5("transport/auth/usrpwd/password", json.dumps("guessed"))
    impostors["wrong password"] = wrong_password
    connected = []
    for what, conf in impostors.items():
        try:
            zenoh.open(conf).close()
            connected.append(what)
        except zenoh.ZError:
            pass
    zenoh.open(_client(creds, "console", endpoint)).close()  # the right file does connect

    # only the solver's credentials may store: a station's forged record is not answered, not filed
    by_station = _store_as(creds, "sim-01", endpoint, "FORGED-1")
    by_console = _store_as(creds, "console", endpoint, "FORGED-2")
    by_solver = _store_as(creds, "solver", endpoint, "CONTROL-1")  # the same request with the right identity

    assert honest.exit_code(300) == 0, "\n".join(honest.lines[-20:] + line.solver.lines[-20:]
                                                   + line.results.lines[-10:])
    forger_code = forger.exit_code(300)
    line.close()
    forged_files = sorted(str(p) for p in line.out.glob(f"SIM-sim-02-*/*/{RECORD_FILE}"))
    forged_files += sorted(str(p) for p in line.out.glob(f"FORGED-*/*/{RECORD_FILE}"))
    outcome = line.account("secure line: impostors, a station under another's keys, a forged record",
                           others=["sim-01"],
                           note=f"{len(impostors)} impostors refused; the forging station's run is not filed "
                                "(it logs that no report came)")
    outcome.problems += [f"impostor connected: {c}" for c in connected] + [f"filed: {f}" for f in forged_files]
    if connected or forged_files:
        outcome.others_ok = False
    record(outcome)
    assert not connected, connected
    assert by_station == [] and by_console == [], (by_station, by_console)
    assert by_solver == ["stored"], by_solver
    assert not forged_files, forged_files
    assert forger_code == 1 and any(re.search(r"no report from the solver", ln) for ln in forger.lines)
    assert any("no fit of run" in ln and "the units were not verified" in ln for ln in forger.lines)
    assert outcome.meets_target and (outcome.expected, outcome.filed, outcome.aborted) == (2, 1, 1), outcome
