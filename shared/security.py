"""The line's credentials and the router's access rules: only the line may speak on the line.

``make_line_security`` writes, for one line: a certificate authority, the router's TLS certificate, a
user/password and a client certificate for every identity (each station, the solver, the results service, the
console service, and the command-line tools' ``operator`` and ``lookup``), the router's json5 (TLS listen
endpoint, mutual TLS, the usrpwd dictionary, an ``access_control`` block that denies everything not granted
below) and one client json5 per identity with its credentials and the CA inline (so an identity's whole secret
is one file). Files holding secrets are written 0600.

What each identity may do (``B`` = ``linecal/v1/<line>``):

* station ``<sid>``: put and declare liveliness tokens under ``B/station/<sid>/**``; see the solvers' alive
  tokens (``B/solver/*/alive``); answer queries for its retained runs (``B/station/<sid>/runs/**``) and
  subscribe to the solver's reports; learn the subscriptions to stations' keys (its declared
  publishers send only where one matches).
* solver: subscribe to every station's samples, events and alive tokens; declare its alive token, the
  ``B/solver/status`` queryable and publish ``B/solver/reports``; the only identity that may query
  ``B/results/store``; query the stations' retained runs and see the other solvers' tokens.
* results: the only identity that may declare the ``B/results/*`` queryables and the results alive token.
* console (the console service alone): subscribe to station states and solver reports; query
  ``B/results/latest/*`` and the solver status; send the stations their commands.
* operator (``linecal command``): send the stations their commands (start, abort, home, jog) and what lookup
  may do.
* lookup (``linecal results show``, ``linecal solver --status``): query ``B/results/latest/*`` and
  ``B/solver/status``; it commands nothing and puts nothing.

The solver may also query its own status (``linecal solver --status`` with the solver's file).

A subject names both the password's user and the certificate's common name, which Zenoh ANDs (a subject is
the combinations of its listed attributes): a session whose password is one identity's and whose certificate
is another's matches no subject and gets the default, deny, on every key. Zenoh opens such a session (it
checks the password against the dictionary and the certificate against the CA, never one against the other),
so it is useless rather than refused.

It also writes the line's record signing key pair (``record-signing.key``, 0600, for the solver;
``record-signing.pub`` for ``linecal results verify``: ``shared.signing``) and ``line.json``, the set's own
record of its line and stations, which ``shared.line_changes`` reads to add or revoke a station later
without reissuing anyone else.

The console's web server gets a certificate of its own from the same CA (``console-https.pem`` and its key,
server authentication, named for the hosts operators type in their browsers): browsers that trust the line's
``ca.pem`` open the console over HTTPS without a warning. ``issue_console_certificate`` makes another one
later from a kept CA (new host names, or one about to expire).

Certificates are made with the ``openssl`` command (present on every Linux line server); the record key and a
revocation list with the ``cryptography`` package (the server profile's). The rules were checked on
eclipse-zenoh 1.10 (Python router session and ``zenohd`` take the same router file).
"""

from __future__ import annotations

import base64
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from shared.atomic import FILE_MODE, write_bytes_atomic
from shared.errors import ConfigError
from shared.wire.keys import LineKeys, check_chunk

Role = Literal["station", "solver", "results", "console", "operator", "lookup"]
ROUTER_FILE = "router.json5"
DICTIONARY_FILE = "users.txt"
CA_CERT_FILE = "ca.pem"
CA_KEY_FILE = "ca.key"
#: Days a generated certificate stays valid (CA and leaf alike); rerun ``linecal deploy certs`` before then.
DEFAULT_VALID_DAYS = 3650
#: The console's HTTPS certificate and key (``tls_cert_file``, ``tls_key_file`` of console.toml).
CONSOLE_CERT_FILE = "console-https.pem"
CONSOLE_KEY_FILE = "console-https.key"
#: Bytes of randomness in a generated password (256 bits).
PASSWORD_BYTES = 32

_INGRESS = ["ingress"]
_EGRESS = ["egress"]


@dataclass(frozen=True)
class Identity:
    """One user of the bus. ``name`` is its Zenoh user name and certificate common name."""

    name: str
    role: Role
    station: str | None = None

    @property
    def client_file(self) -> str:
        return f"client-{self.name}.json5"


def line_identities(stations: Sequence[str]) -> list[Identity]:
    """Every identity of a line: one per station (named like the station), then solver, results, console."""
    if not stations:
        raise ConfigError("a line needs at least one station; give e.g. --stations gimbal-01,gimbal-02")
    seen: set[str] = set()
    out: list[Identity] = []
    for sid in stations:
        check_chunk(sid, "station id")
        if sid in seen:
            raise ConfigError(f"station {sid!r} is given twice; give each station once")
        if sid in ("solver", "results", "console", *CLI_IDENTITIES):
            raise ConfigError(f"station id {sid!r} is the name of a service or command-line identity; rename "
                              "the station")
        seen.add(sid)
        out.append(Identity(sid, "station", sid))
    out += [Identity("solver", "solver"), Identity("results", "results"), Identity("console", "console")]
    out += cli_identities()
    return out


#: The command-line tools' identities (not a service's): ``operator`` for ``linecal command``, ``lookup`` for
#: the look-ups (``linecal results show``, ``linecal solver --status``).
CLI_IDENTITIES: tuple[Literal["operator", "lookup"], ...] = ("operator", "lookup")


def cli_identities() -> list[Identity]:
    """The identities of the command-line tools, one each: ``operator`` commands stations, ``lookup`` only asks."""
    return [Identity(name, name) for name in CLI_IDENTITIES]


def cli_rules(keys: LineKeys, who: Identity) -> list[dict[str, Any]]:
    """The rules of a command-line tool's identity: look-ups (the latest calibrations, the solvers' status) and,
    for ``operator`` only, the stations' commands. Neither may put, declare a queryable, a subscriber or a
    liveliness token anywhere: what they ask is answered, nothing else of the line reaches them."""
    n = who.name
    asked = [keys.results_latest_all, keys.solver_status]
    if who.role == "operator":
        asked.append(keys.all_stations("command"))
    elif who.role != "lookup":
        raise ConfigError(f"bus identity {n} has the {who.role} role, not a command-line tool's")
    return [
        _rule(f"{n}-ask", ["query"], _INGRESS, asked),
        _rule(f"{n}-answers", ["reply"], _EGRESS, asked),
    ]


def _rule(rule_id: str, messages: Iterable[str], flows: list[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": list(messages), "flows": flows, "permission": "allow",
            "key_exprs": list(key_exprs)}


def identity_rules(keys: LineKeys, who: Identity) -> list[dict[str, Any]]:
    """The ``access_control`` rules granted to one identity (everything else is denied)."""
    b = keys.base
    n = who.name
    if who.role in CLI_IDENTITIES:
        return cli_rules(keys, who)
    see_tokens = ["declare_liveliness_subscriber", "liveliness_query"]
    tokens_in = ["liveliness_token", "reply"]  # a liveliness query is answered with replies
    if who.role == "station":
        sid = who.station
        if sid is None:
            raise ConfigError(f"bus identity {n} has the station role but names no station")
        own = f"{b}/station/{sid}/**"
        command = f"{b}/station/{sid}/command"
        return [
            _rule(f"{n}-own-keys", ["put", "delete", "liveliness_token"], _INGRESS, [own]),
            # its command queryable (shared.wire.commands): the console's queries in, the replies out
            _rule(f"{n}-commands", ["declare_queryable", "reply"], _INGRESS, [command]),
            _rule(f"{n}-command-queries", ["query"], _EGRESS, [command]),
            # the subscriptions to stations' keys reach it (the solver's are declared as station/*/...): a
            # declared publisher sends only where it knows of a matching subscriber. It learns no data by this.
            _rule(f"{n}-subscribers", ["declare_subscriber"], _EGRESS, [f"{b}/station/**"]),
            _rule(f"{n}-see-solvers", see_tokens, _INGRESS, [keys.solvers_alive]),
            _rule(f"{n}-solver-tokens", tokens_in, _EGRESS, [keys.solvers_alive]),
            # its retained runs, for a solver to fetch, and the solver's reports that release them
            _rule(f"{n}-runs-queryable", ["declare_queryable", "reply"], _INGRESS,
                  [keys.station(sid, "runs/**")]),
            # queries may name every station at once (`station/*/runs`): only its own queryable answers them
            _rule(f"{n}-runs-queries", ["query"], _EGRESS, [keys.all_stations("runs/**")]),
            _rule(f"{n}-subscribe-reports", ["declare_subscriber"], _INGRESS, [keys.solver_reports]),
            _rule(f"{n}-reports", ["put", "delete"], _EGRESS, [keys.solver_reports]),
        ]
    if who.role == "solver":
        stations = [keys.all_stations(leaf) for leaf in ("samples", "events")]
        return [
            _rule(f"{n}-subscribe-stations", ["declare_subscriber"], _INGRESS, stations),
            _rule(f"{n}-station-data", ["put", "delete"], _EGRESS, stations),
            _rule(f"{n}-see-stations", see_tokens, _INGRESS, [keys.all_stations("alive")]),
            _rule(f"{n}-station-tokens", tokens_in, _EGRESS, [keys.all_stations("alive")]),
            _rule(f"{n}-own-token", ["liveliness_token"], _INGRESS, [keys.solvers_alive]),
            _rule(f"{n}-reports", ["put", "delete"], _INGRESS, [f"{b}/solver/reports"]),
            # who listens to the reports: without it the solver's session may drop a report as unwanted
            _rule(f"{n}-report-listeners", ["declare_subscriber"], _EGRESS, [f"{b}/solver/reports"]),
            _rule(f"{n}-status-queryable", ["declare_queryable", "reply"], _INGRESS, [keys.solver_status]),
            _rule(f"{n}-status-queries", ["query"], _EGRESS, [keys.solver_status]),
            # `linecal solver --status` on the solver's own file asks the running solvers
            _rule(f"{n}-ask-status", ["query"], _INGRESS, [keys.solver_status]),
            _rule(f"{n}-status-answers", ["reply"], _EGRESS, [keys.solver_status]),
            _rule(f"{n}-store", ["query"], _INGRESS, [keys.results_store]),
            _rule(f"{n}-store-replies", ["reply"], _EGRESS, [keys.results_store]),
            _rule(f"{n}-see-results", see_tokens, _INGRESS, [keys.results_alive]),
            _rule(f"{n}-results-token", tokens_in, _EGRESS, [keys.results_alive]),
            # the stations' retained runs (re-delivery) and the other solvers' tokens (ownership)
            _rule(f"{n}-fetch-runs", ["query"], _INGRESS, [keys.all_stations("runs/**")]),
            _rule(f"{n}-run-replies", ["reply", "declare_queryable"], _EGRESS, [keys.all_stations("runs/**")]),
            _rule(f"{n}-see-solvers", see_tokens, _INGRESS, [keys.solvers_alive]),
            _rule(f"{n}-solver-tokens", tokens_in, _EGRESS, [keys.solvers_alive]),
        ]
    if who.role == "results":
        served = [keys.results_store, keys.results_latest_all]
        return [
            _rule(f"{n}-queryables", ["declare_queryable", "reply"], _INGRESS, served),
            _rule(f"{n}-queries", ["query"], _EGRESS, served),
            _rule(f"{n}-own-token", ["liveliness_token"], _INGRESS, [keys.results_alive]),
        ]
    watched = [keys.all_stations("state"), keys.all_stations("events"), f"{b}/solver/reports"]
    asked = [keys.results_latest_all, keys.solver_status, keys.all_stations("command")]
    alive = [keys.all_stations("alive"), keys.solvers_alive, keys.results_alive]
    return [
        _rule(f"{n}-subscribe", ["declare_subscriber"], _INGRESS, watched),
        _rule(f"{n}-watched", ["put", "delete"], _EGRESS, watched),
        _rule(f"{n}-ask", ["query"], _INGRESS, asked),
        _rule(f"{n}-answers", ["reply"], _EGRESS, asked),
        _rule(f"{n}-see-alive", see_tokens, _INGRESS, alive),
        _rule(f"{n}-alive-tokens", tokens_in, _EGRESS, alive),
    ]


def access_control(line: str, identities: Sequence[Identity]) -> dict[str, Any]:
    """The router's ``access_control`` block: default deny, one subject and one policy per identity."""
    keys = LineKeys(line)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for who in identities:
        mine = identity_rules(keys, who)
        rules += mine
        # both the password's user name and the certificate's common name must be this identity's
        subjects.append({"id": f"subject-{who.name}", "usernames": [who.name],
                         "cert_common_names": [who.name]})
        policies.append({"id": f"policy-{who.name}", "rules": [r["id"] for r in mine],
                         "subjects": [f"subject-{who.name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --- certificates -------------------------------------------------------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("the openssl command is not installed; install it (e.g. apt-get install openssl) "
                          "to make the line's certificates")
    done = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise ConfigError(f"openssl {args[0]} failed: {done.stderr.strip()}")


def _make_ca(work: Path, line: str, days: int) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", CA_KEY_FILE, "-out", CA_CERT_FILE, "-days", str(days), "-subj", f"/CN=linecal {line} CA",
             "-extensions", "v3_ca", "-config", str(_req_config(work)), cwd=work)


def _req_config(work: Path) -> Path:
    """A minimal openssl configuration, so the system's openssl.cnf cannot change what is made."""
    conf = work / "req.cnf"
    conf.write_text("[req]\ndistinguished_name=dn\nprompt=no\n[dn]\n[v3_ca]\n"
                    "basicConstraints=critical,CA:TRUE,pathlen:0\nkeyUsage=critical,keyCertSign,cRLSign\n"
                    "subjectKeyIdentifier=hash\n")
    return conf


def _make_leaf(work: Path, name: str, common_name: str, usage: str, sans: Sequence[str], days: int) -> None:
    ext = work / f"{name}.ext"
    lines = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature",
             f"extendedKeyUsage={usage}"]
    if sans:
        lines.append("subjectAltName=" + ",".join(sans))
    ext.write_text("\n".join(lines) + "\n")
    _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={common_name}",
             "-config", str(_req_config(work)), cwd=work)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", CA_CERT_FILE, "-CAkey", CA_KEY_FILE,
             "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", ext.name,
             "-out", f"{name}.pem", cwd=work)


def _san(host: str) -> str:
    """A subjectAltName entry for a host name or an IPv4/IPv6 address (checked: one plain name)."""
    try:
        return f"IP:{ipaddress.ip_address(host)}"
    except ValueError:
        check_chunk(host, "host name")
        return f"DNS:{host}"


def _console_leaf(work: Path, hosts: Sequence[str], days: int) -> None:
    """The console's HTTPS certificate in ``work`` (which holds the CA), for ``hosts`` and loopback."""
    if not hosts:
        raise ConfigError("the console's certificate needs the host name operators open it under, e.g. "
                          "--console-host linecal-server")
    sans = list(dict.fromkeys([*(_san(h) for h in hosts), "DNS:localhost", "IP:127.0.0.1"]))
    _make_leaf(work, "console-https", hosts[0], "serverAuth", sans, days)


def issue_console_certificate(ca_dir: Path, hosts: Sequence[str], valid_days: int = DEFAULT_VALID_DAYS,
                              out: Path | None = None) -> tuple[Path, Path]:
    """Issue the console's HTTPS certificate from the line's CA kept in ``ca_dir`` (``ca.pem``, ``ca.key``) into
    ``out`` (default ``ca_dir``): returns the certificate (0644) and its key (0600)."""
    ca_cert, ca_key = ca_dir / CA_CERT_FILE, ca_dir / CA_KEY_FILE
    if not (ca_cert.is_file() and ca_key.is_file()):
        raise ConfigError(f"{ca_dir} holds no line CA ({CA_CERT_FILE} and {CA_KEY_FILE}); give the directory "
                          "`linecal deploy certs --out` wrote, where the CA's key is kept")
    if valid_days < 1:
        raise ConfigError(f"certificates must be valid for at least 1 day, not {valid_days}")
    target = out if out is not None else ca_dir
    target.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target, prefix=".work-") as tmp:
        work = Path(tmp)
        shutil.copyfile(ca_cert, work / CA_CERT_FILE)
        shutil.copyfile(ca_key, work / CA_KEY_FILE)
        _console_leaf(work, hosts, valid_days)
        _write(target / CONSOLE_CERT_FILE, (work / "console-https.pem").read_text(), secret=False)
        _write(target / CONSOLE_KEY_FILE, (work / "console-https.key").read_text(), secret=True)
    return target / CONSOLE_CERT_FILE, target / CONSOLE_KEY_FILE


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode("ascii")


def _write(path: Path, text: str, secret: bool) -> None:
    """Write a file whole; a secret one is created 0600 (never readable by others, not even for a moment)."""
    write_bytes_atomic(path, text.encode("utf-8"), mode=0o600 if secret else FILE_MODE)


@dataclass(frozen=True)
class LineSecurity:
    """What ``make_line_security`` wrote: the router file, the client file and password of each identity."""

    out: Path
    router_file: Path
    dictionary_file: Path
    ca_file: Path
    client_files: dict[str, Path]
    passwords: dict[str, str]
    console_cert: Path
    console_key: Path
    #: The record signing key (the solver's ``signing_key_file``) and its public key (``linecal results verify``).
    record_key: Path
    record_public_key: Path


def make_line_security(line: str, stations: Sequence[str], out: Path, *, router_host: str = "linecal-server",
                       install_dir: Path | None = None, port: int = 7447,
                       valid_days: int = DEFAULT_VALID_DAYS,
                       console_hosts: Sequence[str] | None = None) -> LineSecurity:
    """Make the line's CA, certificates, passwords and Zenoh files in ``out`` (created; must hold no earlier
    CA: credentials are never overwritten by accident). ``install_dir`` is where the router will read
    ``users.txt`` (default: ``out`` itself); ``router_host`` is the name clients connect to, which the
    router's certificate carries besides localhost and 127.0.0.1; ``console_hosts`` the names the console's
    HTTPS certificate carries (default: ``router_host``, the line server)."""
    check_chunk(line, "line name")
    identities = line_identities(stations)
    if valid_days < 1:
        raise ConfigError(f"certificates must be valid for at least 1 day, not {valid_days}")
    if not 0 < port < 65536:
        raise ConfigError(f"port {port} is not a TCP port; expected 1..65535")
    host_kind = "IP" if router_host.replace(".", "").isdigit() else "DNS"
    check_chunk(router_host, "router host name")
    out.mkdir(parents=True, exist_ok=True)
    if (out / CA_KEY_FILE).exists():
        raise ConfigError(f"{out} already holds a line CA ({CA_KEY_FILE}); remove the directory to make new "
                          "credentials, or give another --out")
    os.chmod(out, 0o700)
    install = (install_dir if install_dir is not None else out).absolute()
    with tempfile.TemporaryDirectory(dir=out, prefix=".work-") as tmp:
        work = Path(tmp)
        _make_ca(work, line, valid_days)
        sans = [f"{host_kind}:{router_host}", "DNS:localhost", "IP:127.0.0.1"]
        _make_leaf(work, "router", "linecal-router", "serverAuth", sans, valid_days)
        for who in identities:
            _make_leaf(work, who.name, who.name, "clientAuth", [], valid_days)
        _console_leaf(work, list(console_hosts) if console_hosts else [router_host], valid_days)
        _write(out / CONSOLE_CERT_FILE, (work / "console-https.pem").read_text(), secret=False)
        _write(out / CONSOLE_KEY_FILE, (work / "console-https.key").read_text(), secret=True)
        ca_b64 = _b64(work / CA_CERT_FILE)
        _write(out / CA_CERT_FILE, (work / CA_CERT_FILE).read_text(), secret=False)
        _write(out / CA_KEY_FILE, (work / CA_KEY_FILE).read_text(), secret=True)
        passwords = {who.name: secrets.token_urlsafe(PASSWORD_BYTES) for who in identities}
        dictionary = out / DICTIONARY_FILE
        _write(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()), secret=True)
        router = {
            "mode": "router",
            "listen": {"endpoints": [f"tls/0.0.0.0:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {
                "link": {"tls": {"root_ca_certificate_base64": ca_b64,
                                 "listen_private_key_base64": _b64(work / "router.key"),
                                 "listen_certificate_base64": _b64(work / "router.pem"),
                                 "enable_mtls": True}},
                "auth": {"usrpwd": {"dictionary_file": str(install / DICTIONARY_FILE)}},
                "shared_memory": {"enabled": False},  # for zenohd too (shared.bus.no_shared_memory says why)
            },
            "access_control": access_control(line, identities),
        }
        router_file = out / ROUTER_FILE
        write_router(router_file, line, install, router)
        clients = {who.name: write_client(out, who, line, router_host, port, ca_b64, work, passwords[who.name])
                   for who in identities}
        record_key, record_public = write_record_key(out)
        write_manifest(out, LineSet(line, router_host, port, str(install), list(stations), []))
    return LineSecurity(out, router_file, dictionary, out / CA_CERT_FILE, clients, passwords,
                        out / CONSOLE_CERT_FILE, out / CONSOLE_KEY_FILE, record_key, record_public)


def write_router(path: Path, line: str, install: Path, router: dict[str, Any]) -> None:
    _write(path, _json5(f"Zenoh router of line {line!r}: TLS with client certificates, a password per identity, "
                        f"default-deny access control. Keep it 0600; it reads {install / DICTIONARY_FILE}.", router),
           secret=True)


def write_client(out: Path, who: Identity, line: str, router_host: str, port: int, ca_b64: str, work: Path,
                 password: str) -> Path:
    """One identity's client file, from its key and certificate in ``work``: its whole secret in one file."""
    conf = {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{router_host}:{port}"], "timeout_ms": -1, "exit_on_failure": False},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate_base64": ca_b64,
                             "connect_private_key_base64": _b64(work / f"{who.name}.key"),
                             "connect_certificate_base64": _b64(work / f"{who.name}.pem"),
                             "enable_mtls": True}},
            "auth": {"usrpwd": {"user": who.name, "password": password}},
            "shared_memory": {"enabled": False},
        },
    }
    path = out / who.client_file
    _write(path, _json5(f"Zenoh client of {who.role} {who.name!r} on line {line!r} ([bus] config_file). Secret: "
                        "keep it 0600.", conf), secret=True)
    return path


def write_record_key(out: Path) -> tuple[Path, Path]:
    """The line's record signing key pair (``shared.signing``): the private key 0600 for the solver, the
    public key for ``linecal results verify``. Refuses to replace a key: records signed with it would no longer
    verify against the line's key."""
    from shared.signing import PRIVATE_KEY_FILE, PUBLIC_KEY_FILE, new_key_pair

    if not out.is_dir():
        raise ConfigError(f"{out} is not a directory; give the directory `linecal deploy certs --out` wrote")
    private_file, public_file = out / PRIVATE_KEY_FILE, out / PUBLIC_KEY_FILE
    if private_file.exists() or public_file.exists():
        raise ConfigError(f"{out} already holds a record signing key ({PRIVATE_KEY_FILE}); the records filed "
                          "with it verify only against it: keep it")
    private, public = new_key_pair()
    _write(private_file, private.decode("ascii"), secret=True)
    _write(public_file, public.decode("ascii"), secret=False)
    return private_file, public_file


#: The set's own record of itself (``line.json``): its line, router host and port, where users.txt is
#: installed, the line's stations and the ones revoked; ``--add-station`` and ``--revoke`` read and update it.
MANIFEST_FILE = "line.json"
MANIFEST_FORMAT = "linecal.line-security"
MANIFEST_VERSION = 1


@dataclass(frozen=True)
class Revoked:
    name: str
    #: The revoked client certificate's serial number (hex), listed in the CRL; "" when it was not found.
    serial: str
    at: str


@dataclass(frozen=True)
class LineSet:
    line: str
    router_host: str
    port: int
    install_dir: str
    stations: list[str]
    revoked: list[Revoked]


def write_manifest(out: Path, made: LineSet) -> None:
    doc = {"format": MANIFEST_FORMAT, "format_version": MANIFEST_VERSION, "line": made.line,
           "router_host": made.router_host, "port": made.port, "install_dir": made.install_dir,
           "stations": made.stations, "revoked": [vars(r) for r in made.revoked]}
    _write(out / MANIFEST_FILE, json.dumps(doc, indent=2) + "\n", secret=False)


def _json5(comment: str, doc: dict[str, Any]) -> str:
    return f"// {comment}\n" + json.dumps(doc, indent=2) + "\n"
