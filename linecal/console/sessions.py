"""Who is logged in, and who may try again: the console's sessions and its answer to repeated failed logins.

A session is a random id (``secrets.token_urlsafe``, 256 bits) the browser holds in an HttpOnly, SameSite=Strict
cookie (Secure under TLS); the server keeps who it belongs to. It ends on logout, after ``session_idle_s``
unused, after ``session_max_s`` in any case, and when its account is removed or given a new password. Sessions
live in the console's memory: a restart logs everyone out.

``LoginLimiter`` counts failed logins per source address and per account name: from ``backoff_after`` failures
on, the next attempt must wait (``backoff_first_s``, doubling up to ``backoff_max_s``) and is refused unchecked
before then; at ``lockout_after`` failures the address or account is locked out for ``lockout_s``. A login
that succeeds clears its address's and account's counts. Both keep bounded state: the oldest entries go first.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from linecal.console.config import LoginPolicy
from linecal.console.users import Account, Role

#: Sessions at most at once (the oldest ends first) and addresses or names whose failures are counted.
MAX_SESSIONS = 2000
MAX_TRACKED = 10_000
#: Bytes of randomness in a session id.
SESSION_BYTES = 32


def fingerprint(account: Account) -> str:
    """What a session remembers of its account's password: a new password ends the session."""
    return hashlib.sha256(account.password_hash.encode()).hexdigest()


@dataclass
class Session:
    user: str
    role: Role
    source: str
    created: float
    last_seen: float
    password: str  # fingerprint of the account's hash at login


class Sessions:
    def __init__(self, policy: LoginPolicy, clock: Callable[[], float] = time.monotonic) -> None:
        self.policy = policy
        self._clock = clock
        self._lock = threading.Lock()
        # keyed by the id's SHA-256: the table holds nothing a browser could present
        self._by_id: OrderedDict[str, Session] = OrderedDict()

    @staticmethod
    def _key(token: str) -> str:
        return hashlib.sha256(token.encode()).hexdigest()

    def open(self, account: Account, source: str) -> str:
        token = secrets.token_urlsafe(SESSION_BYTES)
        now = self._clock()
        with self._lock:
            self._by_id[self._key(token)] = Session(account.name, account.role, source, now, now, fingerprint(account))
            while len(self._by_id) > MAX_SESSIONS:
                self._by_id.popitem(last=False)
        return token

    def get(self, token: str, account: Callable[[str], Account | None]) -> Session | None:
        """The live session of ``token`` (its idle time starts again), with its account's role as it is now;
        None if there is none, it expired, or its account is gone or has another password."""
        now = self._clock()
        key = self._key(token)
        with self._lock:
            s = self._by_id.get(key)
            if s is None:
                return None
            if now - s.last_seen > self.policy.session_idle_s or now - s.created > self.policy.session_max_s:
                del self._by_id[key]
                return None
        current = account(s.user)  # outside the lock: it may read the accounts file
        with self._lock:
            if current is None or fingerprint(current) != s.password:
                self._by_id.pop(key, None)
                return None
            s.role = current.role
            s.last_seen = now
            self._by_id.move_to_end(key)
            return s

    def close(self, token: str) -> Session | None:
        with self._lock:
            return self._by_id.pop(self._key(token), None)

    def count(self) -> int:
        with self._lock:
            return len(self._by_id)


@dataclass
class _Failures:
    count: int = 0
    last: float = 0.0
    locked_until: float = 0.0
    #: Attempts refused unchecked since the last failure.
    held: int = 0


@dataclass(frozen=True)
class Verdict:
    """Whether an attempt may be checked now; if not, ``wait_s`` until it may and whether it is a lock-out."""

    allowed: bool
    wait_s: float = 0.0
    locked: bool = False
    #: Which of the address or the account holds it back ("" when allowed).
    by: str = ""
    #: The first attempt held back since the last failure: the one to log and audit (a guesser hammering a
    #: lock-out must not fill the disk with the same line).
    first: bool = False


class LoginLimiter:
    def __init__(self, policy: LoginPolicy, clock: Callable[[], float] = time.monotonic) -> None:
        self.policy = policy
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: OrderedDict[str, _Failures] = OrderedDict()

    def _entry(self, key: str, now: float) -> _Failures:
        f = self._failures.get(key)
        if f is None or (f.locked_until <= now and now - f.last > self.policy.lockout_s):
            f = self._failures[key] = _Failures()  # nothing for a lock-out's time: forgotten
        self._failures.move_to_end(key)
        while len(self._failures) > MAX_TRACKED:
            self._failures.popitem(last=False)
        return f

    def _wait(self, f: _Failures, now: float) -> tuple[float, bool]:
        if f.locked_until > now:
            return f.locked_until - now, True
        p = self.policy
        if f.count < p.backoff_after:
            return 0.0, False
        delay = min(p.backoff_first_s * 2 ** (f.count - p.backoff_after), p.backoff_max_s)
        return max(0.0, f.last + delay - now), False

    def check(self, source: str, user: str) -> Verdict:
        now = self._clock()
        with self._lock:
            for by, key in (("address", f"addr {source}"), ("account", f"user {user}")):
                f = self._entry(key, now)
                wait, locked = self._wait(f, now)
                if wait > 0:
                    f.held += 1
                    return Verdict(False, wait, locked, by, first=f.held == 1)
        return Verdict(True)

    def failed(self, source: str, user: str) -> tuple[int, int]:
        """Count a failure; returns the failures in a row and the attempts held back before it (the larger of
        the address's and the account's)."""
        now = self._clock()
        counts, held = [], []
        with self._lock:
            for key in (f"addr {source}", f"user {user}"):
                f = self._entry(key, now)
                f.count += 1
                f.last = now
                held.append(f.held)
                f.held = 0
                if f.count >= self.policy.lockout_after:
                    f.locked_until = now + self.policy.lockout_s
                counts.append(f.count)
        return max(counts), max(held)

    def succeeded(self, source: str, user: str) -> None:
        with self._lock:
            for key in (f"addr {source}", f"user {user}"):
                self._failures.pop(key, None)
