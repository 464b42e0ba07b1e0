"""The console's configuration file (``deploy/console.toml``) and the rules that keep it off the network
without accounts and without TLS."""

from __future__ import annotations

import ipaddress
import socket
import tomllib
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from linecal.console.rig_checks import FLAG_CHECKS, RIG_CHECK_KEYS
from services.metrics.config import MetricsConfig
from services.results.audit import AUDIT_FILE, AuditTrail
from services.results.database import check_url
from shared.bus import BusConfig
from shared.errors import ConfigError
from shared.fileconfig import SECRET_ERROR, describe_validation_error, resolve_relative
from shared.frozen import Frozen
from shared.wire.keys import check_chunk

#: The accounts file's name when the console's file names none: beside the console's file.
USERS_FILE = "console-users.json"
#: Keys of the shared credential the console took before accounts: refused, saying how to move on.
_SHARED_CREDENTIAL_KEYS = ("token", "token_file", "user", "password")
#: Slots a start or a validation may name at most (a station's file allows 64).
MAX_SLOTS = 64


class LoginPolicy(Frozen):
    """How the console answers repeated failed logins, and how long a session lives."""

    #: Failed logins (from one address, or for one account) after which each next attempt must wait.
    backoff_after: int = Field(default=3, ge=1)
    #: The first wait (s); it doubles with every further failure, up to ``backoff_max_s``.
    backoff_first_s: float = Field(default=1.0, gt=0)
    backoff_max_s: float = Field(default=60.0, gt=0)
    #: Failed logins after which the address or account is locked out for ``lockout_s``.
    lockout_after: int = Field(default=10, ge=2)
    lockout_s: float = Field(default=900.0, gt=0)
    #: A session unused this long ends (s); one never lasts longer than ``session_max_s``.
    session_idle_s: float = Field(default=1800.0, gt=0)
    session_max_s: float = Field(default=43200.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> LoginPolicy:
        if self.lockout_after <= self.backoff_after:
            raise ValueError(f"lockout_after ({self.lockout_after}) must be more than backoff_after "
                             f"({self.backoff_after}): the back-off comes first")
        return self


class ControlCharts(Frozen):
    """The control charts of each station's rig checks (``charts.py``, ``control.py``) and the yield by hour."""

    #: Each station's first runs, which set its charts' centre lines and limits. Limits from fewer runs scatter
    #: with the baseline's own noise and signal falsely more often (docs/control-charts.md: a stable gimbal is
    #: flagged at 9 % of its runs with 50, 15 % with 25).
    baseline_runs: int = Field(default=50, ge=2, le=1000)
    #: Runs after the baseline that a chart shows and judges at most: the station's latest.
    history_runs: int = Field(default=200, ge=8, le=5000)
    #: A rule that fired at one of a station's latest this many runs flags the station on the line page.
    recent_runs: int = Field(default=1, ge=1, le=1000)
    #: The charts (checks as ``charts.RIG_CHECKS`` names them) and the Western Electric rules that flag a
    #: station on the line page; every chart is judged by every rule on the Charts page.
    flag_checks: list[str] = list(FLAG_CHECKS)
    flag_rules: list[Literal[1, 2, 3, 4]] = [1, 2, 3, 4]
    #: Hours the yield by hour covers, the present one the last.
    yield_hours: int = Field(default=24, ge=1, le=24 * 31)
    #: Per station, when its baseline starts again (a serviced gimbal, a servo replaced): its runs before this
    #: time are left out of its charts and the first runs after it are its new baseline. A time without an
    #: offset is UTC.
    baseline_from: dict[str, datetime] = {}

    @model_validator(mode="after")
    def _check(self) -> ControlCharts:
        for sid in self.baseline_from:
            check_chunk(sid, "station id")
        unknown = [k for k in self.flag_checks if k not in RIG_CHECK_KEYS]
        if unknown:
            raise ValueError(f"flag_checks names {', '.join(unknown)}, which the console does not chart; the charted "
                             f"checks are {', '.join(RIG_CHECK_KEYS)}")
        return self


class ConsoleConfig(Frozen):
    line: str
    #: Address and port the web server binds. Off loopback the console needs its accounts and TLS.
    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=0, le=65535)
    bus: BusConfig = BusConfig()
    #: The results service's ``out`` directory: the index is read only; the audit trail is written beside it.
    results_dir: Path
    #: The accounts (``linecal console user add``), mode 0600; default ``console-users.json`` beside this file.
    users_file: Path | None = None
    #: The audit trail (SQLite); default ``audit.sqlite`` in ``results_dir``, beside the results index.
    audit_file: Path | None = None
    #: The plant's record database (``postgresql://...``, as the results services' ``database``): the console
    #: writes its line's audit trail there (not to ``audit_file``) and searches every line's records.
    database: str | None = None
    #: The console's TLS certificate and key (PEM; ``linecal deploy certs`` makes them), both or neither.
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None
    #: Host names and addresses browsers may reach the console under (the Host and Origin headers); default:
    #: the bound address, or this machine's names and addresses when bound to every address.
    allowed_hosts: list[str] | None = None
    #: The line's stations: the console shows these only and ignores any other station id on the bus.
    stations: list[str] | None = None
    #: Bytes a request body may have (a batch, a login): larger ones are refused before they are read whole.
    max_request_bytes: int = Field(default=65536, ge=1024, le=16 * 1024 * 1024)
    login: LoginPolicy = LoginPolicy()
    #: Slots shown per station before its first run says how many it has.
    slots_per_station: int = Field(default=2, ge=1, le=MAX_SLOTS)
    #: Seconds a station command may take to be answered.
    command_timeout_s: float = Field(default=5.0, gt=0)
    #: The console's Prometheus metrics (the stations' gauges among them) and health endpoints, on a port of
    #: their own beside the web pages (off unless the file turns them on).
    metrics: MetricsConfig = MetricsConfig()
    #: The control charts of the rig checks and the yield by hour (the Charts page; flags on the line page).
    control: ControlCharts = ControlCharts()

    @field_validator("database")
    @classmethod
    def _database(cls, url: str | None) -> str | None:
        try:
            return None if url is None else check_url(url)
        except ValueError as exc:  # the URL may hold a password: not shown
            raise PydanticCustomError(SECRET_ERROR, str(exc)) from None

    @model_validator(mode="before")
    @classmethod
    def _no_shared_credential(cls, data: Any) -> Any:
        if isinstance(data, dict):
            given = [k for k in _SHARED_CREDENTIAL_KEYS if k in data]
            if given:
                raise ValueError(
                    f"{' and '.join(given)}: the console no longer takes a shared token or password; give every "
                    "person an account instead (`linecal console user add NAME --role operator --config "
                    "console.toml`, kept hashed in the users file beside it), then remove "
                    f"{', '.join(given)} from the file (and delete the old token file)")
        return data

    @model_validator(mode="after")
    def _check(self) -> ConsoleConfig:
        check_chunk(self.line, "line name")
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("give both tls_cert_file and tls_key_file, or neither")
        for sid in self.stations or []:
            check_chunk(sid, "station id")
        if self.stations is not None and len(set(self.stations)) != len(self.stations):
            raise ValueError("stations names a station twice; give each once")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert_file is not None

    @property
    def audit_path(self) -> Path:
        return self.audit_file if self.audit_file is not None else self.results_dir / AUDIT_FILE

    def audit_trail(self, create: bool = True) -> AuditTrail:
        """The line's audit trail: in the plant database with ``database``, else the SQLite file."""
        return AuditTrail(self.audit_path, create, database=self.database, trail=self.line)


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback address (a name is resolved; ``0.0.0.0`` is not)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False  # cannot tell: treat as exposed
    return bool(infos) and all(ipaddress.ip_address(str(i[4][0]).split("%")[0]).is_loopback for i in infos)


def check_exposure(cfg: ConsoleConfig, accounts: bool) -> None:
    """Refuse to serve a non-loopback address without accounts (anyone on that network could start and abort
    runs) or without TLS (passwords and session cookies would cross it in clear text)."""
    if is_loopback(cfg.host):
        return
    where = f"{cfg.host}:{cfg.port}"
    if not accounts:
        raise ConfigError(
            f"refusing to serve the console on {where} without accounts: anyone on that network could start and "
            "abort runs; make one per person (`linecal console user add NAME --role operator --config "
            "console.toml`), or bind host = \"127.0.0.1\"")
    if not cfg.tls:
        raise ConfigError(
            f"refusing to serve the console on {where} over plain HTTP: passwords and session cookies would cross "
            "the network readable; set tls_cert_file and tls_key_file (`linecal deploy certs` issues them from the "
            "line's CA), or bind host = \"127.0.0.1\"")


def load_console(path: Path) -> ConsoleConfig:
    """The console's file, its relative paths read from its own folder; ``users_file`` defaults to
    ``console-users.json`` beside it."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    doc.setdefault("users_file", USERS_FILE)
    resolve_relative(doc, path.parent, ("results_dir", "users_file", "audit_file", "tls_cert_file", "tls_key_file"))
    try:
        return ConsoleConfig.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"{path} is invalid: {describe_validation_error(exc)}") from exc
