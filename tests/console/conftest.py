"""A real results store written by the real ResultStore, a real line view on a real router, a recording fake
in place of the stations' command queryable, real accounts (argon2id, with cheap parameters so that tests are
quick), a real audit trail beside the results index, a clock the tests move by hand, and the console's real
application behind Starlette's client."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from argon2 import PasswordHasher
from starlette.testclient import TestClient

from linecal.console.app import create_app
from linecal.console.config import ConsoleConfig
from linecal.console.live import LineView
from linecal.console.trail import ConsoleAudit
from linecal.console.users import Accounts, Role, new_account
from services.results.audit import AUDIT_FILE, AuditTrail
from services.results.store import ResultStore
from shared.bus import BusConfig
from shared.records import Verdict
from tests.services.results.units import store_request

LINE = "test-line"
#: argon2id with the smallest cost: the same code path, quick enough for hundreds of logins in a test.
CHEAP = PasswordHasher(time_cost=1, memory_cost=1024, parallelism=1)
#: The accounts of the tests: user -> (role, password).
USERS = {"vera": (Role.VIEWER, "looks-at-the-gauges"), "olga": (Role.OPERATOR, "runs-the-batches-7"),
         "emil": (Role.ENGINEER, "tunes-every-gimbal")}
#: Where the test client says it connects to (the console's default names for a loopback address).
BASE_URL = "http://127.0.0.1:8080"

#: (serial, run id, station, verdict, ended_at) of the records on file.
RECORDS = [
    ("SN-1", "g1-run-1", "g1", Verdict.FAIL, "2025-03-01T08:00:00+00:00"),
    ("SN-1", "g1-run-2", "g1", Verdict.PASS, "2025-03-02T09:00:00+00:00"),
    ("SN-2", "g2-run-1", "g2", Verdict.PASS, "2025-03-02T10:00:00+00:00"),
    ("SN-3", "g2-run-1", "g2", Verdict.FAIL, "2025-03-03T11:00:00+00:00"),
]


@pytest.fixture
def results_dir(tmp_path: Path) -> Path:
    out = tmp_path / "results"
    store = ResultStore(out)
    for serial, run_id, station, verdict, ended in RECORDS:
        req = store_request(serial, run_id)
        record = req.record.model_copy(update={"station": station, "verdict": verdict, "ended_at": ended})
        store.store(record, {n: t.encode() for n, t in req.files.items()})
    (out / "SN-1" / "g1-run-2" / "accel.png").write_bytes(b"\x89PNG fake plot")
    store.close()
    return out


class Commands:
    """Stands in for the stations: records every command and answers with ``reply``."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, dict[str, Any]]] = []
        self.reply: dict[str, Any] = {"accepted": True, "reason": "", "run_id": "g1-run-3"}

    def __call__(self, station: str, payload: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        self.sent.append((station, payload))
        return self.reply


@pytest.fixture
def commands() -> Commands:
    return Commands()


@pytest.fixture
def view(router: str, client: Callable[[], zenoh.Session]) -> Iterator[LineView]:
    v = LineView(client(), LINE, ["g1"], slots_per_station=2)
    yield v
    v.close()


def console_config(results_dir: Path, router: str = "tcp/127.0.0.1:1", **kw: Any) -> ConsoleConfig:
    return ConsoleConfig(line=LINE, bus=BusConfig(connect=[router]), results_dir=results_dir, **kw)


class Clock:
    """Time as the console's sessions and login back-off see it, moved by the test."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock() -> Clock:
    return Clock()


def make_accounts() -> Accounts:
    return Accounts({name: new_account(name, role, password, CHEAP) for name, (role, password) in USERS.items()},
                    hasher=CHEAP)


@pytest.fixture
def accounts() -> Accounts:
    return make_accounts()


@pytest.fixture
def trail(results_dir: Path) -> Iterator[AuditTrail]:
    t = AuditTrail(results_dir / AUDIT_FILE)
    yield t
    t.close()


def login(c: TestClient, user: str, password: str | None = None, next_url: str = "/") -> Any:
    """Log ``c`` in through the login form, as a browser does; the response (a redirect when it worked)."""
    return c.post("/login", data={"user": user, "password": password if password is not None else USERS[user][1],
                                  "next": next_url}, follow_redirects=False)


@pytest.fixture
def make_client(results_dir: Path, view: LineView, commands: Commands, accounts: Accounts, trail: AuditTrail,
                clock: Clock) -> Iterator[Callable[..., TestClient]]:
    """``make(user=None, auth=True, base_url=BASE_URL, **config)``: a client of the console, logged in as ``user``
    if one is given; ``auth=False`` serves without accounts (loopback only)."""
    clients: list[TestClient] = []

    def make(user: str | None = None, auth: bool = True, base_url: str = BASE_URL, **kw: Any) -> TestClient:
        app = create_app(console_config(results_dir, **kw), view, commands, audit=ConsoleAudit(trail),
                         accounts=accounts if auth else None, clock=clock)
        c = TestClient(app, base_url=base_url)
        clients.append(c)
        if user is not None:
            assert login(c, user).status_code == 303
        return c

    yield make
    for c in clients:
        c.close()
