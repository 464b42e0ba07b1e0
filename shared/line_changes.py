"""A station added to, or revoked from, a line whose credentials ``make_line_security`` made, without
reissuing anyone else's.

``add_station``: a client certificate from the kept CA, a password and a client file for the new station;
its user and password appended to ``users.txt``; the router's ``access_control`` made again from the new
station list; the station in ``line.json``. ``revoke_station``: the station's user and password out of
``users.txt`` (its session is refused: the router checks the password of every identity), its rules and
subject out of the router's ``access_control`` (it could do nothing if it connected), its certificate's
serial in ``revoked.crl`` (a CRL signed by the line's CA, for whatever else trusts the CA), its client file
removed, the station moved to ``revoked`` in ``line.json``.

Every other file of the set stays byte for byte as it was (the CA, the router's TLS material, every other
client file, the console's certificate, the record signing key): only the router file, ``users.txt``,
``line.json`` and the CRL change, so the router is restarted with the new router file and ``users.txt`` and
nothing else is installed again.

A set made before ``line.json`` existed is read from its router file and the solver's client file.
"""

from __future__ import annotations

import base64
import json
import secrets
import shutil
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from shared.errors import ConfigError
from shared.security import (
    CA_CERT_FILE,
    CA_KEY_FILE,
    CLI_IDENTITIES,
    DEFAULT_VALID_DAYS,
    DICTIONARY_FILE,
    MANIFEST_FILE,
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    PASSWORD_BYTES,
    ROUTER_FILE,
    Identity,
    LineSet,
    Revoked,
    _b64,
    _make_leaf,
    _write,
    access_control,
    line_identities,
    write_client,
    write_manifest,
    write_router,
)
from shared.wire.keys import check_chunk

#: The CA's revocation list of the line's client certificates (PEM).
CRL_FILE = "revoked.crl"
#: The identities that are not stations (a set made before the command-line tools' has no such users: their
#: rules then match no one).
_SERVICES = ("solver", "results", "console", *CLI_IDENTITIES)


@dataclass(frozen=True)
class Change:
    """What changed in the set: the files written and removed, and the station's client file (added)."""

    written: list[Path]
    removed: list[Path]
    client_file: Path | None = None


def _read_json5(path: Path) -> dict[str, Any]:
    """A json5 file as ``make_line_security`` writes it: ``//`` comment lines, then JSON."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}; give the directory `linecal deploy certs --out` "
                          "wrote") from exc
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    try:
        doc = json.loads(body)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path} is not a file `linecal deploy certs` wrote ({exc}); a router file edited by hand "
                          "cannot be changed here: make the line's credentials again") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path} is not a file `linecal deploy certs` wrote")
    return doc


def read_set(out: Path) -> LineSet:
    """The set in ``out``: from its ``line.json``, or (a set made before it) from its router and solver files."""
    if not (out / CA_KEY_FILE).is_file() or not (out / CA_CERT_FILE).is_file():
        raise ConfigError(f"{out} holds no line CA ({CA_CERT_FILE} and {CA_KEY_FILE}); give the directory "
                          "`linecal deploy certs --out` wrote, where the CA's key is kept")
    manifest = out / MANIFEST_FILE
    if manifest.is_file():
        try:
            doc = json.loads(manifest.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot read {manifest}: {exc}; it is the set's record of its stations, as `linecal "
                              "deploy certs` wrote it (its revoked stations are only there): restore it from a "
                              "copy") from exc
        if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT \
                or doc.get("format_version") != MANIFEST_VERSION:
            found = (doc.get("format"), doc.get("format_version")) if isinstance(doc, dict) else (None, None)
            raise ConfigError(f"{manifest} is format {found[0]!r} version {found[1]!r}; this linecal reads "
                              f"{MANIFEST_FORMAT!r} version {MANIFEST_VERSION}: upgrade linecal")
        try:
            return LineSet(doc["line"], doc["router_host"], int(doc["port"]), doc["install_dir"],
                           list(doc["stations"]), [Revoked(**r) for r in doc["revoked"]])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{manifest} lacks {exc} or holds it in another shape; restore it from a copy (its "
                              "revoked stations are only there)") from exc
    router = _read_json5(out / ROUTER_FILE)
    solver = _read_json5(out / "client-solver.json5")
    try:
        names = [s["usernames"][0] for s in router["access_control"]["subjects"]]
        stations = [n for n in names if n not in _SERVICES]
        own = next(r for r in router["access_control"]["rules"] if r["id"] == f"{stations[0]}-own-keys")
        line = own["key_exprs"][0].removeprefix("linecal/v1/").split("/")[0]
        port = int(router["listen"]["endpoints"][0].rsplit(":", 1)[1])
        install = str(Path(router["transport"]["auth"]["usrpwd"]["dictionary_file"]).parent)
        host = solver["connect"]["endpoints"][0].removeprefix("tls/").rsplit(":", 1)[0]
    except (KeyError, IndexError, StopIteration, ValueError, TypeError) as exc:
        raise ConfigError(f"{out / ROUTER_FILE} is not a router file `linecal deploy certs` wrote ({exc!r} not "
                          "found): make the line's credentials again") from exc
    return LineSet(line, host, port, install, stations, [])


def _router_again(out: Path, made: LineSet, stations: list[str]) -> Path:
    """The router file with the access rules of ``stations``; every other part of it as it was."""
    router = _read_json5(out / ROUTER_FILE)
    router["access_control"] = access_control(made.line, line_identities(stations))
    path = out / ROUTER_FILE
    write_router(path, made.line, Path(made.install_dir), router)
    return path


def _users(out: Path) -> list[str]:
    try:
        return (out / DICTIONARY_FILE).read_text(encoding="utf-8").splitlines(keepends=True)
    except OSError as exc:
        raise ConfigError(f"cannot read {out / DICTIONARY_FILE}: {exc.strerror}") from exc


def add_station(out: Path, name: str, valid_days: int = DEFAULT_VALID_DAYS) -> Change:
    """Add station ``name`` to the set in ``out`` (see the module's text)."""
    made = read_set(out)
    check_chunk(name, "station id")
    if name in made.stations:
        raise ConfigError(f"station {name!r} is already on line {made.line}; to give it new credentials, revoke it "
                          f"first (--revoke {name}), then add it again")
    if name in _SERVICES:
        raise ConfigError(f"station id {name!r} is the name of a service identity; rename the station")
    if valid_days < 1:
        raise ConfigError(f"certificates must be valid for at least 1 day, not {valid_days}")
    stations = [*made.stations, name]
    who = Identity(name, "station", name)
    password = secrets.token_urlsafe(PASSWORD_BYTES)
    with tempfile.TemporaryDirectory(dir=out, prefix=".work-") as tmp:
        work = Path(tmp)
        shutil.copyfile(out / CA_CERT_FILE, work / CA_CERT_FILE)
        shutil.copyfile(out / CA_KEY_FILE, work / CA_KEY_FILE)
        _make_leaf(work, name, name, "clientAuth", [], valid_days)
        client = write_client(out, who, made.line, made.router_host, made.port, _b64(work / CA_CERT_FILE), work,
                              password)
    users = [u for u in _users(out) if not u.startswith(f"{name}:")]
    _write(out / DICTIONARY_FILE, "".join([*users, f"{name}:{password}\n"]), secret=True)
    router = _router_again(out, made, stations)
    write_manifest(out, LineSet(made.line, made.router_host, made.port, made.install_dir, stations,
                                [r for r in made.revoked]))
    return Change([client, out / DICTIONARY_FILE, router, out / MANIFEST_FILE], [], client)


def _certificate_serial(client_file: Path) -> str:
    """The serial (hex) of the client certificate a client file holds; "" when it holds none."""
    from cryptography import x509

    try:
        tls = _read_json5(client_file)["transport"]["link"]["tls"]
        cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
    except (ConfigError, KeyError, TypeError, ValueError):
        return ""
    return format(cert.serial_number, "x")


def _write_crl(out: Path, revoked: list[Revoked], valid_days: int) -> Path:
    """The CA's CRL of every revoked client certificate (PEM), signed with the line's CA key."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    ca = x509.load_pem_x509_certificate((out / CA_CERT_FILE).read_bytes())
    key = serialization.load_pem_private_key((out / CA_KEY_FILE).read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{out / CA_KEY_FILE} is not the EC key `linecal deploy certs` makes; make the line's "
                          "credentials again")
    now = datetime.now(UTC)
    builder = (x509.CertificateRevocationListBuilder().issuer_name(ca.subject).last_update(now)
               .next_update(now + timedelta(days=valid_days)))
    for r in revoked:
        if r.serial:
            builder = builder.add_revoked_certificate(
                x509.RevokedCertificateBuilder().serial_number(int(r.serial, 16))
                .revocation_date(datetime.fromisoformat(r.at)).build())
    crl = builder.sign(key, hashes.SHA256())
    path = out / CRL_FILE
    _write(path, crl.public_bytes(serialization.Encoding.PEM).decode("ascii"), secret=False)
    return path


def revoke_station(out: Path, name: str, valid_days: int = DEFAULT_VALID_DAYS) -> Change:
    """Revoke station ``name`` of the set in ``out`` (see the module's text)."""
    made = read_set(out)
    if name in _SERVICES:
        raise ConfigError(f"{name!r} is a service identity, not a station; a service's credentials are replaced by "
                          "making the line's credentials again")
    if name not in made.stations:
        raise ConfigError(f"station {name!r} is not on line {made.line} (its stations: {', '.join(made.stations)})")
    stations = [s for s in made.stations if s != name]
    if not stations:
        raise ConfigError(f"station {name!r} is the line's last station; add its replacement first (--add-station "
                          f"NAME), then revoke it")
    client = out / Identity(name, "station", name).client_file
    revoked = [*made.revoked, Revoked(name, _certificate_serial(client), datetime.now(UTC).isoformat())]
    users = [u for u in _users(out) if not u.startswith(f"{name}:")]
    _write(out / DICTIONARY_FILE, "".join(users), secret=True)
    router = _router_again(out, made, stations)
    crl = _write_crl(out, revoked, valid_days)
    write_manifest(out, LineSet(made.line, made.router_host, made.port, made.install_dir, stations, revoked))
    # its secrets are of no use now, and a copy left here could be installed again by mistake
    client.unlink(missing_ok=True)
    return Change([out / DICTIONARY_FILE, router, crl, out / MANIFEST_FILE], [client])
