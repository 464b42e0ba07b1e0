"""The console's accounts: one per person, a role each, passwords kept only as argon2id hashes.

Roles: a **viewer** looks (line, units, results); an **operator** also starts and aborts batches; an
**engineer** also homes and jogs gimbals, reads the audit trail and changes settings. The accounts file
(``console-users.json`` beside the console's file, JSON) is written by ``linecal console user`` with mode 0600
and refused when anyone but its owner may read it: a hash is still something to guess passwords against.
The running console reads it again when it changes, so an account added, removed, demoted or given a new
password counts at the next request (a removed account's or changed password's sessions end).
"""

from __future__ import annotations

import json
import logging
import re
import stat
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Literal

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError
from pydantic import ValidationError

from shared.atomic import write_bytes_atomic
from shared.errors import ConfigError
from shared.fileconfig import describe_validation_error
from shared.frozen import Frozen
from shared.wire.commands import USER_NAME_PATTERN, USER_NAME_RULE

log = logging.getLogger("linecal.console")

FORMAT = "linecal.console-users"
#: Characters a password needs at least.
MIN_PASSWORD_CHARS = 12
#: Passwords (and their stems) too common to take whatever their length.
_COMMON = frozenset({"password", "passwort", "passw0rd", "linecal", "console", "operator", "engineer", "viewer",
                     "admin", "administrator", "letmein", "welcome", "changeme", "qwerty", "qwertyuiop", "azerty",
                     "iloveyou", "monkey", "dragon", "secret", "default", "calibration", "gimbal"})
_LEET = str.maketrans("013457@$", "oleastas")
#: How often (s) the running console looks whether the accounts file changed.
RELOAD_EVERY_S = 1.0


class Role(StrEnum):
    VIEWER = "viewer"
    OPERATOR = "operator"
    ENGINEER = "engineer"


#: What each role may do; every page's look-ups are ``view``.
PERMISSIONS: dict[Role, frozenset[str]] = {
    Role.VIEWER: frozenset({"view"}),
    Role.OPERATOR: frozenset({"view", "start", "abort"}),
    Role.ENGINEER: frozenset({"view", "start", "abort", "home", "jog", "settings", "audit"}),
}


def may(role: Role, action: str) -> bool:
    return action in PERMISSIONS[role]


class Account(Frozen):
    name: str
    role: Role
    #: argon2id, in its encoded form (``$argon2id$v=19$m=...,t=...,p=...$salt$hash``).
    password_hash: str
    changed_at: str


class AccountsDoc(Frozen):
    format: Literal["linecal.console-users"] = "linecal.console-users"
    version: Literal[1] = 1
    accounts: list[Account] = []


def check_name(name: str) -> str:
    if not re.fullmatch(USER_NAME_PATTERN, name):
        raise ConfigError(f"{name!r} is not a user name: expected {USER_NAME_RULE}, e.g. alice or a.smith")
    return name


def check_password(name: str, password: str) -> None:
    """Refuse a password that is short, little more than common words and digits, holds the user's own name, or
    repeats a few characters."""
    if len(password) < MIN_PASSWORD_CHARS:
        raise ConfigError(f"the password has {len(password)} characters; give at least {MIN_PASSWORD_CHARS} (a few "
                          "unrelated words make a long one that is easy to type)")
    # the letters left once digits, signs and the common words are taken out (l33t spellings read as letters)
    stem = re.sub(r"[^a-z]", "", password.lower().translate(_LEET))
    for word in sorted(_COMMON, key=len, reverse=True):
        stem = stem.replace(word, "")
    if len(stem) < 4 or len(set(stem)) < 3 or len(set(password)) < 4:
        raise ConfigError("that password is one of the first an attacker tries; choose another (a few unrelated "
                          "words)")
    if name.lower() in password.lower():
        raise ConfigError(f"the password contains the user name {name!r}; choose one that does not")


def _check_mode(path: Path) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(f"the console's accounts file {path} is mode {mode:04o}: others than its owner may read "
                          f"the password hashes in it; make it private with `chmod 600 {path}`")


def read_accounts(path: Path) -> dict[str, Account]:
    """The accounts of ``path``; ``ConfigError`` if it is missing, not private (0600) or not an accounts file."""
    try:
        _check_mode(path)
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"the console's accounts file {path} does not exist; make the first account with "
                          f"`linecal console user add NAME --role engineer --config console.toml`") from None
    except OSError as exc:
        raise ConfigError(f"cannot read the console's accounts file {path}: {exc.strerror}; it must be readable "
                          "by the console's user (and by no one else: mode 0600)") from exc
    try:
        doc = AccountsDoc.model_validate_json(text)
    except ValidationError as exc:
        raise ConfigError(f"{path} is not a console accounts file: {describe_validation_error(exc)}; it is "
                          "written by `linecal console user`") from exc
    return {a.name: a for a in doc.accounts}


def write_accounts(path: Path, accounts: dict[str, Account]) -> None:
    """Write the file whole, 0600 from its first byte, replacing the old one atomically."""
    doc = AccountsDoc(accounts=sorted(accounts.values(), key=lambda a: a.name))
    try:
        write_bytes_atomic(path, (json.dumps(doc.model_dump(mode="json"), indent=2) + "\n").encode("utf-8"),
                           mode=0o600)
    except OSError as exc:
        raise ConfigError(f"cannot write the console's accounts file {path}: {exc.strerror}; run the command as the "
                          "console's user (e.g. sudo -u linecal linecal console user ...)") from exc


def new_account(name: str, role: Role, password: str, hasher: PasswordHasher) -> Account:
    check_name(name)
    check_password(name, password)
    return Account(name=name, role=role, password_hash=hasher.hash(password),
                   changed_at=datetime.now(UTC).isoformat(timespec="seconds"))


class Accounts:
    """The accounts the running console checks logins against: from the file (read again when it changes) or,
    for ``linecal demo --console``, held in memory only (``path`` None)."""

    def __init__(self, accounts: dict[str, Account], path: Path | None = None, hasher: PasswordHasher | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = path
        self.hasher = hasher if hasher is not None else PasswordHasher()
        self._accounts = dict(accounts)
        self._clock = clock
        self._lock = threading.Lock()
        #: Why no account can be used just now (the file became unreadable or open to others), else "".
        self.problem = ""
        self._seen = self._stamp()
        self._looked = clock()
        # a hash to check a password against when the name is unknown: both answers take the same time
        self._dummy = self.hasher.hash("no account has this password")

    @classmethod
    def load(cls, path: Path, hasher: PasswordHasher | None = None,
             clock: Callable[[], float] = time.monotonic) -> Accounts:
        accounts = read_accounts(path)
        if not accounts:
            raise ConfigError(f"the console's accounts file {path} holds no account; add one with `linecal console "
                              "user add NAME --role engineer --config console.toml`")
        return cls(accounts, path, hasher, clock)

    def _stamp(self) -> tuple[int, int, int] | None:
        if self.path is None:
            return None
        try:
            st = self.path.stat()
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def _refresh(self) -> None:
        """Read the file again if it changed (looked at once per ``RELOAD_EVERY_S``, under ``_lock``); a file that
        became unreadable or open to others leaves no account: nobody logs in until it is fixed."""
        if self.path is None or self._clock() - self._looked < RELOAD_EVERY_S:
            return
        self._looked = self._clock()
        stamp = self._stamp()
        if stamp == self._seen:
            return
        self._seen = stamp
        try:
            self._accounts = read_accounts(self.path)
            self.problem = ""
        except ConfigError as exc:
            self._accounts = {}
            self.problem = str(exc)
            log.error("no one can log in to the console until its accounts file is fixed: %s", exc)

    def get(self, name: str) -> Account | None:
        with self._lock:
            self._refresh()
            return self._accounts.get(name)

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._accounts)

    def verify(self, name: str, password: str) -> Account | None:
        """The account if ``password`` is its password (slow on purpose: argon2id; call it off the event loop)."""
        account = self.get(name)
        try:
            self.hasher.verify(account.password_hash if account is not None else self._dummy, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        return account
