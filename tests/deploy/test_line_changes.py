"""A station added to and one revoked from an existing line (``linecal deploy certs --add-station`` and
``--revoke``): every other file byte for byte as it was, and on real Zenoh sessions through a router started
from the changed router file, the added station speaks under its keys, the revoked one cannot open a session
and the others connect with the files they already had."""

from __future__ import annotations

import base64
import json
import queue
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509

from linecal.cli import main
from shared.line_changes import read_set
from shared.security import make_line_security
from shared.wire.keys import LineKeys
from tests.conftest import free_port

LINE = "line-c"
KEYS = LineKeys(LINE)
WAIT_S = 10.0
#: What a change may rewrite; every other file of the set stays as it was.
CHANGED = {"router.json5", "users.txt", "line.json"}
#: The set's directory and its files as made, after st3 was added, after st1 was revoked.
Steps = tuple[Path, dict[str, bytes], dict[str, bytes], dict[str, bytes]]


def _files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _json5(data: bytes) -> dict[str, object]:
    doc: dict[str, object] = json.loads(data.decode().split("\n", 1)[1])
    return doc


@pytest.fixture(scope="module")
def changed(tmp_path_factory: pytest.TempPathFactory) -> Steps:
    """The set made for st1 and st2, then st3 added, then st1 revoked: the files at each step."""
    out = tmp_path_factory.mktemp("change") / "line-c"
    make_line_security(LINE, ["st1", "st2"], out, router_host="localhost")
    made = _files(out)
    assert main(["deploy", "certs", "--out", str(out), "--add-station", "st3"]) == 0
    added = _files(out)
    assert main(["deploy", "certs", "--out", str(out), "--revoke", "st1"]) == 0
    revoked = _files(out)
    return out, made, added, revoked


def test_adding_a_station_leaves_every_other_file_as_it_was(changed: Steps) -> None:
    out, made, added, _ = changed
    assert set(added) - set(made) == {"client-st3.json5"} and set(made) <= set(added)
    assert {n for n in made if made[n] != added[n]} == CHANGED
    # the users file: every line as it was, the new station's appended
    before, after = made["users.txt"].decode().splitlines(), added["users.txt"].decode().splitlines()
    assert after[:-1] == before and after[-1].startswith("st3:") and len(after[-1]) > 40
    # the router file: its TLS material and the rest as they were; only the access rules are new
    old, new = _json5(made["router.json5"]), _json5(added["router.json5"])
    assert {k: v for k, v in old.items() if k != "access_control"} == \
        {k: v for k, v in new.items() if k != "access_control"}
    subjects = [s["id"] for s in new["access_control"]["subjects"]]  # type: ignore[index]
    assert subjects == ["subject-st1", "subject-st2", "subject-st3", "subject-solver", "subject-results",
                        "subject-console", "subject-operator", "subject-lookup"]
    assert stat.S_IMODE((out / "users.txt").stat().st_mode) == 0o600
    assert stat.S_IMODE((out / "client-st3.json5").stat().st_mode) == 0o600


def test_revoking_a_station_leaves_every_other_file_as_it_was(changed: Steps) -> None:
    _, _, added, revoked = changed
    assert set(added) - set(revoked) == {"client-st1.json5"} and set(revoked) - set(added) == {"revoked.crl"}
    assert {n for n in revoked if n in added and added[n] != revoked[n]} == CHANGED
    users = revoked["users.txt"].decode().splitlines()
    assert [u for u in added["users.txt"].decode().splitlines() if not u.startswith("st1:")] == users
    acl = json.dumps(_json5(revoked["router.json5"])["access_control"])
    assert "st1" not in acl and "subject-st3" in acl
    manifest = json.loads(revoked["line.json"])
    assert manifest["stations"] == ["st2", "st3"] and [r["name"] for r in manifest["revoked"]] == ["st1"]
    # the CRL, signed by the line's CA, lists st1's certificate
    tls = _json5(added["client-st1.json5"])["transport"]["link"]["tls"]  # type: ignore[index]
    cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
    crl = x509.load_pem_x509_crl(revoked["revoked.crl"])
    ca = x509.load_pem_x509_certificate(revoked["ca.pem"])
    assert crl.is_signature_valid(ca.public_key())  # type: ignore[arg-type]
    assert [r.serial_number for r in crl] == [cert.serial_number]
    assert manifest["revoked"][0]["serial"] == format(cert.serial_number, "x")


def test_changes_are_refused_with_what_to_do(changed: Steps, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = changed[0]
    before = _files(out)
    for args, said in ((["--add-station", "st2"], "already on line line-c; to give it new credentials, revoke it"),
                       (["--revoke", "st1"], "station 'st1' is not on line line-c"),
                       (["--revoke", "solver"], "a service identity, not a station"),
                       (["--add-station", "a/b"], "not a valid name"),
                       (["--add-station", "st4", "--line", "x"], "--line cannot change an existing line")):
        assert main(["deploy", "certs", "--out", str(out), *args]) == 2
        assert said in capsys.readouterr().err
    assert main(["deploy", "certs", "--out", str(tmp_path), "--add-station", "st4"]) == 2
    assert "holds no line CA" in capsys.readouterr().err
    assert _files(out) == before  # a refused change writes nothing


def test_a_set_made_before_line_json_is_read_from_its_router_file(tmp_path: Path) -> None:
    out = tmp_path / "old"
    make_line_security(LINE, ["st1", "st2"], out, router_host="linecal-server", port=7448,
                       install_dir=Path("/etc/linecal/secure"))
    expected = read_set(out)
    (out / "line.json").unlink()
    assert read_set(out) == expected  # line, host, port, install dir and stations, from the router file


@pytest.fixture(scope="module")
def endpoint(changed: Steps) -> Iterator[str]:
    conf = zenoh.Config.from_file(str(changed[0] / "router.json5"))
    port = free_port()
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    try:
        yield f"tls/localhost:{port}"
    finally:
        router.close()


def _open(client_file: bytes, where: Path, endpoint: str, timeout_ms: int = 5000) -> zenoh.Session:
    path = where / "client.json5"
    path.write_bytes(client_file)
    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))  # fail instead of waiting for the router
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))
    return zenoh.open(conf)


def test_on_the_changed_line_the_added_station_speaks_and_the_revoked_one_cannot_connect(
        changed: Steps, endpoint: str,
        tmp_path: Path) -> None:
    _, made, added, revoked = changed
    with pytest.raises(zenoh.ZError):  # its old file (kept somewhere) opens nothing now
        _open(added["client-st1.json5"], tmp_path, endpoint, timeout_ms=1000).close()
    solver = _open(revoked["client-solver.json5"], tmp_path, endpoint)  # the files installed before, unchanged
    st2 = _open(made["client-st2.json5"], tmp_path, endpoint)
    st3 = _open(revoked["client-st3.json5"], tmp_path, endpoint)
    try:
        got: queue.Queue[tuple[str, bytes]] = queue.Queue()
        sub = solver.declare_subscriber(KEYS.all_stations("samples"),
                                        lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
        for sid, session in (("st3", st3), ("st2", st2)):
            while True:  # the subscription reaches the station through the router before its first sample
                session.put(KEYS.station(sid, "samples"), b"hello")
                try:
                    item = got.get(timeout=0.2)
                    break
                except queue.Empty:
                    continue
            assert item == (KEYS.station(sid, "samples"), b"hello")
        # the added station, too, speaks only under its own keys
        st3.put(KEYS.station("st2", "samples"), b"forged")
        st3.put(KEYS.station("st3", "samples"), b"marker")
        while (item := got.get(timeout=WAIT_S))[1] == b"hello":
            pass
        assert item == (KEYS.station("st3", "samples"), b"marker")
        sub.undeclare()
    finally:
        for s in (solver, st2, st3):
            s.close()


def test_a_set_made_before_records_were_signed_gets_its_key_pair(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "old"
    made = make_line_security(LINE, ["st1"], out, router_host="localhost")
    made.record_key.unlink()
    made.record_public_key.unlink()
    assert main(["deploy", "record-key", "--out", str(out)]) == 0
    assert "key id sha256:" in capsys.readouterr().out
    assert stat.S_IMODE(made.record_key.stat().st_mode) == 0o600
    assert stat.S_IMODE(made.record_public_key.stat().st_mode) == 0o644
    kept = made.record_key.read_bytes()
    assert main(["deploy", "record-key", "--out", str(out)]) == 2  # never replaced: records verify against it
    assert "already holds a record signing key" in capsys.readouterr().err
    assert made.record_key.read_bytes() == kept
