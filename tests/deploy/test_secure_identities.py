"""Who may do what on the secure line, key family by key family, on real sessions through a router started from
the generated file: the look-up identity's queries are answered and nothing it sends is delivered, the
operator's commands reach a station, and a session whose password is one identity's and whose certificate is
another's gets nothing at all. Every probe is first shown to get through for the identities it is meant for
(so that a probe that never works cannot pass for a refusal); then what the probed session got is gathered for
a bounded time on one queue."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from linecal.cli import main
from shared.security import LineSecurity, make_line_security
from shared.wire.commands import CommandReply
from shared.wire.keys import LineKeys
from tests.conftest import free_port
from tests.services.results.units import store_request

LINE = "line-i"
KEYS = LineKeys(LINE)
#: How long a delivery meant to happen may take (a declaration reaching the router first).
WAIT_S = 10.0
#: How long the probed session is watched for anything reaching it, or anything of it reaching the line.
QUIET_S = 1.5
PROBED = b"probed"


@dataclass(frozen=True)
class Family:
    """One key family of the line and who rightfully speaks and listens on it."""

    name: str
    key: str
    speaker: str  # the publisher, the queryable or the token's declarer
    listener: str  # the subscriber, the querier or the token's watcher


PUBLISHED = [Family("station samples", KEYS.station("st1", "samples"), "st1", "solver"),
             Family("station events", KEYS.station("st1", "events"), "st1", "solver"),
             Family("station state", KEYS.station("st1", "state"), "st1", "console"),
             Family("solver reports", KEYS.solver_reports, "solver", "st1")]
QUERIED = [Family("station command", KEYS.station_command("st1"), "st1", "console"),
           Family("station runs", KEYS.station_runs("st1"), "st1", "solver"),
           Family("solver status", KEYS.solver_status, "solver", "lookup"),
           Family("results store", KEYS.results_store, "results", "solver"),
           Family("results latest", KEYS.results_latest("U1"), "results", "lookup")]
TOKENS = [Family("station alive", KEYS.station("st1", "alive"), "st1", "solver"),
          Family("solver alive", KEYS.solver_alive("w1"), "solver", "st1"),
          Family("results alive", KEYS.results_alive, "results", "console")]


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LineSecurity]:
    """The line's files, made for a free port so that every client file reaches the router as it is, and the
    router started from its file (on loopback)."""
    port = free_port()
    made = make_line_security(LINE, ["st1", "st2"], tmp_path_factory.mktemp("sec") / LINE, router_host="localhost",
                              port=port)
    conf = zenoh.Config.from_file(str(made.router_file))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    try:
        yield made
    finally:
        router.close()


def _client(made: LineSecurity, name: str, certificate_of: str | None = None) -> zenoh.Config:
    """``name``'s client file, tried once; with ``certificate_of``, that identity's certificate and key instead."""
    conf = zenoh.Config.from_file(str(made.client_files[name]))
    conf.insert_json5("connect/timeout_ms", json.dumps(5000))
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))
    if certificate_of is not None:
        other = json.loads(made.client_files[certificate_of].read_text().split("\n", 1)[1])["transport"]["link"]["tls"]
        for key in ("connect_private_key_base64", "connect_certificate_base64"):
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(other[key]))
    return conf


@pytest.fixture()
def open_as(made: LineSecurity) -> Iterator[Callable[..., zenoh.Session]]:
    sessions: list[zenoh.Session] = []

    def _open(name: str, certificate_of: str | None = None) -> zenoh.Session:
        sessions.append(zenoh.open(_client(made, name, certificate_of)))
        return sessions[-1]

    yield _open
    for s in sessions:
        s.close()


def _gathered(got: queue.Queue[str], for_s: float) -> set[str]:
    """Whatever ``got`` receives within ``for_s`` seconds from now."""
    out: set[str] = set()
    deadline = time.monotonic() + for_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            out.add(got.get(timeout=left))
        except queue.Empty:
            break
    return out


def _until(what: str, attempt: Callable[[], bool]) -> None:
    """Repeat ``attempt`` until it says it got through, for at most WAIT_S."""
    deadline = time.monotonic() + WAIT_S
    while not attempt():
        assert time.monotonic() < deadline, f"{what} never got through for the identity it is meant for"


def _heard(proof: queue.Queue[bytes], expected: bytes) -> bool:
    try:
        while proof.get(timeout=0.2) != expected:
            pass
        return True
    except queue.Empty:
        return False


def what_gets_through(rightful: Callable[[str], zenoh.Session], probed: Callable[[], zenoh.Session]) -> set[str]:
    """Each probe of the line's key families that got through for the identity ``probed`` opens sessions of
    ("hear", "put", "delete", "ask", "answer", "see" or "token", then the family), each first shown to get
    through for the identities meant. The probed identity listens on one session and speaks on another: a
    session delivers its own puts to its own subscribers and answers its own queries, router or not."""
    got: queue.Queue[str] = queue.Queue()
    listening, speaking = probed(), probed()
    keep: list[object] = []
    as_: dict[str, zenoh.Session] = {}

    def session(name: str) -> zenoh.Session:
        if name not in as_:
            as_[name] = rightful(name)
        return as_[name]

    # -- publications: the probed session subscribes beside the rightful subscriber; then it puts and deletes
    proofs: dict[str, queue.Queue[bytes]] = {}
    for f in PUBLISHED:
        proofs[f.name] = proof = queue.Queue()
        keep.append(listening.declare_subscriber(f.key, lambda s, f=f: got.put(f"hear {f.name}")))

        def on_sample(s: zenoh.Sample, f: Family = f, proof: queue.Queue[bytes] = proof) -> None:
            if s.kind == zenoh.SampleKind.DELETE:
                got.put(f"delete {f.name}")
            elif s.payload.to_bytes() == PROBED:
                got.put(f"put {f.name}")
            else:
                proof.put(s.payload.to_bytes())
        keep.append(session(f.listener).declare_subscriber(f.key, on_sample))
    # -- queries: the rightful queryable and one of the probed session, each saying whose answer it is
    for f in QUERIED:
        def real(q: zenoh.Query, f: Family = f) -> None:
            if q.payload is not None and q.payload.to_bytes() == PROBED:
                got.put(f"ask {f.name}")  # the probed session's query arrived
            q.reply(f.key, b"real")

        def forged(q: zenoh.Query, f: Family = f) -> None:
            got.put(f"answer {f.name}")  # a query reached the probed session's queryable
            q.reply(f.key, b"forged")
        keep.append(session(f.speaker).declare_queryable(f.key, real))
        keep.append(listening.declare_queryable(f.key, forged))
    # -- liveliness: the probed session watches each family as the rightful watcher does
    forging = threading.Event()
    token_proofs: dict[str, queue.Queue[bytes]] = {}
    for f in TOKENS:
        token_proofs[f.name] = tproof = queue.Queue()
        keep.append(listening.liveliness().declare_subscriber(f.key, lambda s, f=f: got.put(f"see {f.name}"),
                                                           history=True))

        def on_token(s: zenoh.Sample, f: Family = f, tproof: queue.Queue[bytes] = tproof) -> None:
            if forging.is_set():
                got.put(f"token {f.name}")
            else:
                tproof.put(b"put" if s.kind == zenoh.SampleKind.PUT else b"delete")
        keep.append(session(f.listener).liveliness().declare_subscriber(f.key, on_token, history=True))

    # the probes get through for the rightful identities
    for f in PUBLISHED:
        _until(f"a put on {f.key}", lambda f=f: session(f.speaker).put(f.key, b"probe") or _heard(proofs[f.name],
                                                                                                  b"probe"))

    def really_answered(f: Family) -> bool:
        answers = [r.ok.payload.to_bytes() for r in session(f.listener).get(
            f.key, target=zenoh.QueryTarget.ALL, timeout=2.0) if r.ok is not None]
        if b"forged" in answers:
            got.put(f"answer {f.name}")
        return b"real" in answers
    for f in QUERIED:
        _until(f"a query on {f.key}", lambda f=f: really_answered(f))
    tokens = [session(f.speaker).liveliness().declare_token(f.key) for f in TOKENS]
    for f in TOKENS:
        _until(f"the token {f.key}", lambda f=f: _heard(token_proofs[f.name], b"put"))
    # the probed session asks (queries and tokens at once, each bounded): what it is answered got through
    asked = [(f, speaking.get(f.key, payload=PROBED, timeout=QUIET_S)) for f in QUERIED]
    looked = [(f, speaking.liveliness().get(f.key, timeout=QUIET_S)) for f in TOKENS]
    for f, replies in asked:
        if any(r.ok is not None for r in replies):
            got.put(f"ask {f.name}")
    for f, replies in looked:
        if any(r.ok is not None for r in replies):
            got.put(f"see {f.name}")
    for token in tokens:
        token.undeclare()
    for f in TOKENS:
        _until(f"the end of the token {f.key}", lambda f=f: _heard(token_proofs[f.name], b"delete"))

    # the probed session speaks: puts, deletes and tokens on every family
    forging.set()
    for f in PUBLISHED:
        speaking.put(f.key, PROBED)
        speaking.delete(f.key)
    forged_tokens = [speaking.liveliness().declare_token(f.key) for f in TOKENS]
    # a marker after them on each family reaches its subscriber (and would have been preceded by them)
    for f in PUBLISHED:
        _until(f"a marker on {f.key}", lambda f=f: session(f.speaker).put(f.key, b"marker") or _heard(
            proofs[f.name], b"marker"))
    through = _gathered(got, QUIET_S)
    for e in [*keep, *forged_tokens]:
        e.undeclare()  # type: ignore[attr-defined]
    return through


LOOKUPS = {"ask solver status", "ask results latest"}


def test_the_lookup_identity_is_answered_and_commands_nothing(open_as: Callable[..., zenoh.Session]) -> None:
    assert what_gets_through(open_as, lambda: open_as("lookup")) == LOOKUPS


def test_the_operator_identity_commands_stations_and_looks_up(open_as: Callable[..., zenoh.Session]) -> None:
    assert what_gets_through(open_as, lambda: open_as("operator")) == LOOKUPS | {"ask station command"}


@pytest.mark.parametrize(("password", "certificate"), [("solver", "st1"), ("st1", "solver"), ("lookup", "console")])
def test_a_password_and_a_certificate_of_two_identities_get_nothing(open_as: Callable[..., zenoh.Session],
                                                                   password: str, certificate: str) -> None:
    # Zenoh checks the password against the dictionary and the certificate against the CA, never one against
    # the other, so such a session opens (were it refused, there would be nothing left to show); every
    # subject of the router names both, so it matches none and gets the default: deny
    try:
        open_as(password, certificate_of=certificate)
    except zenoh.ZError:
        return
    assert what_gets_through(open_as, lambda: open_as(password, certificate_of=certificate)) == set()


# -- the command-line tools with their own files, as they are written ----------------------------------------


def _client_file(made: LineSecurity, name: str) -> str:
    return str(made.client_files[name])


def test_the_command_line_tools_work_with_their_own_identities(
        made: LineSecurity, open_as: Callable[..., zenoh.Session], capsys: pytest.CaptureFixture[str]) -> None:
    st1, solver, results = open_as("st1"), open_as("solver"), open_as("results")
    commands: queue.Queue[bytes] = queue.Queue()

    def on_command(q: zenoh.Query) -> None:
        commands.put(q.payload.to_bytes() if q.payload is not None else b"")
        q.reply(q.key_expr, CommandReply(accepted=True).model_dump_json().encode())
    record = store_request("U1").record
    entities = [st1.declare_queryable(KEYS.station_command("st1"), on_command),
                solver.declare_queryable(KEYS.solver_status, lambda q: q.reply(KEYS.solver_status, b'{"runs": 7}')),
                results.declare_queryable(KEYS.results_latest_all, lambda q: q.reply(
                    KEYS.results_latest("U1"), record.model_dump_json().encode(), attachment=b"/results/U1"))]
    # the console's own queries are answered once every declaration has reached the router
    console = open_as("console")
    _until("the look-ups", lambda: all(any(r.ok is not None for r in console.get(k, timeout=2.0)) for k in (
        KEYS.station_command("st1"), KEYS.solver_status, KEYS.results_latest("U1"))))
    while not commands.empty():
        commands.get()
    capsys.readouterr()

    lookup = _client_file(made, "lookup")
    assert main(["results", "show", "U1", "--zenoh-config", lookup, "--line", LINE]) == 0
    assert "U1" in capsys.readouterr().out
    assert main(["solver", "--status", "--zenoh-config", lookup, "--line", LINE]) == 0
    assert json.loads(capsys.readouterr().out) == {"runs": 7}
    # the solver asks its own status with its own file
    assert main(["solver", "--status", "--zenoh-config", _client_file(made, "solver"), "--line", LINE]) == 0
    assert json.loads(capsys.readouterr().out) == {"runs": 7}
    operator = _client_file(made, "operator")
    assert main(["command", "--zenoh-config", operator, "--line", LINE, "--station", "st1", "--user", "alice",
                 "home"]) == 0
    assert "home accepted by station st1" in capsys.readouterr().out
    assert b'"home"' in commands.get(timeout=WAIT_S)
    # the look-up identity commands nothing: no station answers it, and the station never hears it
    assert main(["command", "--zenoh-config", lookup, "--line", LINE, "--station", "st1", "--timeout-s", "1",
                 "home"]) == 3
    assert "only the operator's identity" in capsys.readouterr().err
    with pytest.raises(queue.Empty):
        commands.get(timeout=QUIET_S)
    for e in entities:
        e.undeclare()


def test_a_client_file_is_tried_once_when_its_router_is_away(made: LineSecurity, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    # the generated files wait for the router for ever (the services start before it); a command does not
    away = tmp_path / "client-lookup.json5"
    text = made.client_files["lookup"].read_text()
    away.write_text(text.replace(f"tls/localhost:{_port(made)}", f"tls/localhost:{free_port()}"))
    started = time.monotonic()
    assert main(["results", "show", "U1", "--zenoh-config", str(away), "--line", LINE]) == 3
    assert time.monotonic() - started < WAIT_S
    assert f"cannot reach the router at the endpoints of {away}" in capsys.readouterr().err


def _port(made: LineSecurity) -> int:
    conf = json.loads(made.client_files["lookup"].read_text().split("\n", 1)[1])
    return int(conf["connect"]["endpoints"][0].rsplit(":", 1)[1])
