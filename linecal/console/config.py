"""The console's configuration file (``deploy/console.toml``) and the rule that keeps it off the network
without credentials."""

from __future__ import annotations

import ipaddress
import socket
from pathlib import Path

from pydantic import Field, model_validator

from shared.bus import BusConfig
from shared.errors import ConfigError
from shared.fileconfig import load_toml
from shared.frozen import Frozen
from shared.wire.keys import check_chunk


class ConsoleConfig(Frozen):
    line: str
    #: Address and port the web server binds; a non-loopback host needs ``token`` or ``user``/``password``.
    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=0, le=65535)
    bus: BusConfig = BusConfig()
    #: The results service's ``out`` directory, read only (the console never creates it).
    results_dir: Path
    #: A shared secret sent as ``Authorization: Bearer <token>`` (or once as ``?token=``, kept in a cookie).
    token: str | None = Field(default=None, min_length=16)
    #: A file holding the token (first line), so the configuration file itself holds no secret.
    token_file: Path | None = None
    #: HTTP basic credentials, both or neither.
    user: str | None = None
    password: str | None = Field(default=None, min_length=8)
    #: Slots shown per station before its first run says how many it has.
    slots_per_station: int = Field(default=2, ge=1, le=64)
    #: Seconds a station command may take to be answered.
    command_timeout_s: float = Field(default=5.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> ConsoleConfig:
        check_chunk(self.line, "line name")
        if (self.user is None) != (self.password is None):
            raise ValueError("give both user and password, or neither")
        if self.token is not None and self.token_file is not None:
            raise ValueError("give token or token_file, not both")
        return self

    @property
    def has_credentials(self) -> bool:
        return self.token is not None or self.token_file is not None or self.user is not None

    def with_token_file_read(self) -> ConsoleConfig:
        """This configuration with ``token`` read from ``token_file`` (unchanged without one)."""
        if self.token_file is None:
            return self
        try:
            lines = self.token_file.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise ConfigError(f"cannot read the console's token file {self.token_file}: {exc.strerror}; create it "
                              "with one random line of 16+ characters (`openssl rand -hex 32`), mode 0600") from exc
        token = lines[0].strip() if lines else ""
        if len(token) < 16:
            raise ConfigError(f"the console's token file {self.token_file} holds {len(token)} characters on its first "
                              "line; expected a token of 16 or more (e.g. `openssl rand -hex 32`)")
        return self.model_copy(update={"token": token, "token_file": None})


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


def check_exposure(cfg: ConsoleConfig) -> None:
    """Refuse to serve a non-loopback address without credentials: anyone on the network could start runs."""
    if not cfg.has_credentials and not is_loopback(cfg.host):
        raise ConfigError(
            f"refusing to serve the console on {cfg.host}:{cfg.port} without credentials: anyone on that network "
            "could start and abort runs; set `token` (16+ characters) or `user` and `password` in the file, "
            "or bind host = \"127.0.0.1\"")


def load_console(path: Path) -> ConsoleConfig:
    return load_toml(path, ConsoleConfig, ("results_dir", "token_file"))
