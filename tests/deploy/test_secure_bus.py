"""The secure line: real Zenoh sessions on loopback through a Python router started from the generated
router file. Every "not delivered" is shown against a marker sent after it on an allowed key."""

from __future__ import annotations

import json
import queue
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from linecal.cli import main
from shared.errors import ConfigError
from shared.security import LineSecurity, access_control, line_identities, make_line_security
from shared.wire.keys import LineKeys
from tests.conftest import free_port

LINE = "line-a"
KEYS = LineKeys(LINE)
WAIT_S = 10.0


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> LineSecurity:
    return make_line_security(LINE, ["st1", "st2"], tmp_path_factory.mktemp("sec") / "line-a",
                              router_host="localhost")


@pytest.fixture(scope="module")
def endpoint(made: LineSecurity) -> Iterator[str]:
    port = free_port()
    conf = zenoh.Config.from_file(str(made.router_file))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    try:
        yield f"tls/localhost:{port}"
    finally:
        router.close()


def _config(made: LineSecurity, name: str, endpoint: str, timeout_ms: int = 5000) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(made.client_files[name]))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))  # fail instead of waiting for the router
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))
    return conf


@pytest.fixture()
def open_as(made: LineSecurity, endpoint: str) -> Iterator[object]:
    sessions: list[zenoh.Session] = []

    def _open(name: str) -> zenoh.Session:
        sessions.append(zenoh.open(_config(made, name, endpoint)))
        return sessions[-1]

    yield _open
    for s in sessions:
        s.close()


def test_a_client_without_the_lines_credentials_cannot_connect(made: LineSecurity, endpoint: str) -> None:
    right = zenoh.open(_config(made, "st1", endpoint))  # the generated file does connect
    right.close()
    refused = 1000  # a refused session fails on this timeout; the right one above opened well within it
    no_password = _config(made, "st1", endpoint, refused)
    no_password.insert_json5("transport/auth/usrpwd", json.dumps({}))
    wrong_password = _config(made, "st1", endpoint, refused)
    wrong_password.insert_json5("transport/auth/usrpwd/password", json.dumps(made.passwords["st2"]))
    no_certificate = _config(made, "st1", endpoint, refused)
    no_certificate.insert_json5("transport/link/tls/connect_private_key_base64", "null")
    no_certificate.insert_json5("transport/link/tls/connect_certificate_base64", "null")
    for conf in (no_password, wrong_password, no_certificate):
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()


def test_plain_tcp_is_not_served(made: LineSecurity, endpoint: str) -> None:
    conf = _config(made, "st1", endpoint.replace("tls/", "tcp/"), 1000)
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()


def test_a_station_speaks_only_under_its_own_keys(open_as: object) -> None:
    solver = open_as("solver")  # type: ignore[operator]
    st1 = open_as("st1")  # type: ignore[operator]
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    sub = solver.declare_subscriber(KEYS.all_stations("samples"),
                                    lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
    # the subscription reaches st1 through the router before st1's marker does (wait for a first delivery)
    while True:
        st1.put(KEYS.station("st1", "samples"), b"hello")
        try:
            got.get(timeout=0.2)
            break
        except queue.Empty:
            continue
    st1.put(KEYS.station("st2", "samples"), b"forged")
    st1.put(KEYS.station("st1", "samples"), b"marker")
    while (item := got.get(timeout=WAIT_S))[1] == b"hello":
        pass
    assert item == (KEYS.station("st1", "samples"), b"marker")
    sub.undeclare()


def test_a_station_hears_the_solvers_reports_and_cannot_forge_one(open_as: object) -> None:
    solver = open_as("solver")  # type: ignore[operator]
    st1 = open_as("st1")  # type: ignore[operator]
    st2 = open_as("st2")  # type: ignore[operator]
    got: queue.Queue[bytes] = queue.Queue()
    sub = st2.declare_subscriber(KEYS.solver_reports, lambda s: got.put(s.payload.to_bytes()))
    for _ in range(int(WAIT_S / 0.2)):  # until the subscription has reached the router
        solver.put(KEYS.solver_reports, b"report")
        try:
            assert got.get(timeout=0.2) == b"report"
            break
        except queue.Empty:
            continue
    else:
        raise AssertionError(f"a station's subscription to {KEYS.solver_reports} got no report in {WAIT_S} s")
    st1.put(KEYS.solver_reports, b"forged")  # a station's "fitted" for another's run would be believed
    solver.put(KEYS.solver_reports, b"marker")
    while (item := got.get(timeout=WAIT_S)) == b"report":
        pass
    assert item == b"marker"
    sub.undeclare()


def test_a_station_cannot_show_another_stations_alive_token(open_as: object) -> None:
    solver = open_as("solver")  # type: ignore[operator]
    st1 = open_as("st1")  # type: ignore[operator]
    got: queue.Queue[str] = queue.Queue()
    # with history: a token that reaches the router before this subscription is reported all the same
    sub = solver.liveliness().declare_subscriber(
        KEYS.all_stations("alive"), lambda s: got.put(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None,
        history=True)
    forged = st1.liveliness().declare_token(KEYS.station("st2", "alive"))
    own = st1.liveliness().declare_token(KEYS.station("st1", "alive"))
    assert got.get(timeout=WAIT_S) == KEYS.station("st1", "alive")
    assert got.empty()
    forged.undeclare()
    own.undeclare()
    sub.undeclare()


def test_only_the_results_service_answers_for_the_results(open_as: object) -> None:
    solver = open_as("solver")  # type: ignore[operator]
    st1 = open_as("st1")  # type: ignore[operator]
    results = open_as("results")  # type: ignore[operator]
    fake = st1.declare_queryable(KEYS.results_store, lambda q: q.reply(KEYS.results_store, b"fake"))
    real = results.declare_queryable(KEYS.results_store, lambda q: q.reply(KEYS.results_store, b"real"))
    answers: list[bytes] = []
    while not answers:  # until the real queryable's declaration has reached the solver's router
        answers = [r.ok.payload.to_bytes() for r in
                   solver.get(KEYS.results_store, target=zenoh.QueryTarget.ALL, timeout=WAIT_S) if r.ok]
    assert answers == [b"real"]
    # nor may a station ask the results service to file anything (its own queryable answers it locally)
    asked = [r.ok.payload.to_bytes() for r in
             st1.get(KEYS.results_store, target=zenoh.QueryTarget.ALL, timeout=WAIT_S) if r.ok]
    assert asked == [b"fake"]
    fake.undeclare()
    real.undeclare()


def test_files_holding_secrets_are_private(made: LineSecurity) -> None:
    secret = [made.router_file, made.dictionary_file, made.out / "ca.key", *made.client_files.values(),
              made.record_key]
    for path in secret:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    for path in (made.ca_file, made.record_public_key, made.out / "line.json"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path
    users = dict(line.split(":", 1) for line in made.dictionary_file.read_text().splitlines())
    assert users == made.passwords
    assert set(users) == {"st1", "st2", "solver", "results", "console", "operator", "lookup"}
    assert len(set(users.values())) == 7 and all(len(p) >= 40 for p in users.values())


def test_station_rules_name_only_its_own_keys() -> None:
    acl = access_control(LINE, line_identities(["st1", "st2"]))
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    st1 = next(p for p in acl["policies"] if p["subjects"] == ["subject-st1"])
    rules = {r["id"]: r for r in acl["rules"]}
    granted_in = [k for rid in st1["rules"] for k in rules[rid]["key_exprs"]
                  if {"put", "liveliness_token"} & set(rules[rid]["messages"])
                  and "ingress" in rules[rid]["flows"]]
    assert granted_in == [f"linecal/v1/{LINE}/station/st1/**"]
    store = [rid for rid, r in rules.items() if KEYS.results_store in r["key_exprs"]
             and "query" in r["messages"] and r["flows"] == ["ingress"]]
    assert store == ["solver-store"]
    serve = [rid for rid, r in rules.items() if "declare_queryable" in r["messages"]
             and any("/results/" in k for k in r["key_exprs"])]
    assert serve == ["results-queryables"]


def test_the_command_line_identities_only_ask() -> None:
    acl = access_control(LINE, line_identities(["st1"]))
    rules = {r["id"]: r for r in acl["rules"]}
    for who in ("lookup", "operator"):
        policy = next(p for p in acl["policies"] if p["subjects"] == [f"subject-{who}"])
        mine = [rules[rid] for rid in policy["rules"]]
        assert [(r["messages"], r["flows"]) for r in mine] == [(["query"], ["ingress"]), (["reply"], ["egress"])]
        asked = set(mine[0]["key_exprs"])
        assert {KEYS.results_latest_all, KEYS.solver_status} <= asked
        assert (KEYS.all_stations("command") in asked) == (who == "operator")
        # a rule applies only to a session whose password and certificate are both the identity's
        assert next(s for s in acl["subjects"] if s["id"] == f"subject-{who}") == {
            "id": f"subject-{who}", "usernames": [who], "cert_common_names": [who]}


def test_station_names_are_checked() -> None:
    for bad in (["st1", "st1"], [], ["a/b"], ["solver"], ["lookup"], ["operator"]):
        with pytest.raises(ConfigError):
            line_identities(bad)


def test_deploy_certs_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "creds"
    assert main(["deploy", "certs", "--line", LINE, "--stations", "g1,g2,g3", "--out", str(out),
                 "--install-dir", "/etc/linecal/secure"]) == 0
    assert "client g3:" in capsys.readouterr().out
    router = zenoh.Config.from_file(str(out / "router.json5"))
    assert json.loads(router.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/linecal/secure/users.txt"
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    client = json.loads((out / "client-g2.json5").read_text().split("\n", 1)[1])
    assert client["connect"]["endpoints"] == ["tls/linecal-server:7447"]
    assert client["transport"]["auth"]["usrpwd"]["user"] == "g2"
    # credentials are never overwritten by a second run
    assert main(["deploy", "certs", "--line", LINE, "--stations", "g1", "--out", str(out)]) == 2


def test_the_console_gets_an_https_certificate_from_the_lines_ca(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    import subprocess

    out = tmp_path / "creds"
    assert main(["deploy", "certs", "--line", LINE, "--stations", "g1", "--out", str(out), "--host", "linecal-server",
                 "--console-host", "console.line-a.example", "--console-host", "10.0.0.5"]) == 0
    said = capsys.readouterr().out
    assert "console HTTPS:" in said and "console-https.pem" in said
    cert, key = out / "console-https.pem", out / "console-https.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and stat.S_IMODE(cert.stat().st_mode) == 0o644

    def text(path: Path) -> str:
        return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", "-text"], capture_output=True,
                              text=True, check=True).stdout
    shown = text(cert)
    assert "DNS:console.line-a.example" in shown and "IP Address:10.0.0.5" in shown and "DNS:localhost" in shown
    assert "TLS Web Server Authentication" in shown
    verified = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(cert)], capture_output=True,
                              text=True)
    assert verified.returncode == 0, verified.stderr
    # later, from the kept CA: other names
    assert main(["deploy", "console-cert", "--ca-dir", str(out), "--console-host", "linecal-server",
                 "--out", str(tmp_path / "again")]) == 0
    assert "DNS:linecal-server" in text(tmp_path / "again" / "console-https.pem")
    assert main(["deploy", "console-cert", "--ca-dir", str(tmp_path), "--console-host", "x"]) == 2
    assert "holds no line CA" in capsys.readouterr().err
