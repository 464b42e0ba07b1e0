"""Shared fixtures: a real Zenoh router on a free loopback port, sessions connected to it, and one set of solvers
for the whole session; and the tiers every test is sorted into (``make test-quick`` runs the unit tier)."""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

import pytest
import zenoh

from services.calibration.field import FieldFitter
from services.calibration.gyro import GyroFitter
from services.solver.fitting import BatchFitter, FitSettings, UnitFit
from shared.bus import BusConfig, open_session
from shared.limits import Limits
from shared.unit_dataset import UnitDataset
from tests import postgres
from tests.record_db import RecordDb

# -- tiers ----------------------------------------------------------------------------------------------------
#: The tiers, cheapest first; a test is in the highest one it reaches.
TIERS = ("unit", "bus", "process", "browser", "faults", "soak")
#: A test that requests one of these fixtures (directly or through another fixture) talks over a real bus
#: (``demo_unit`` runs a unit through the in-process line).
BUS_FIXTURES = frozenset({"router", "client", "make_line", "demo_unit"})
#: A test module that uses one of these names starts real sessions (bus) or other processes (process) itself.
_MODULE_NAMES = {"process": ("subprocess", "Proc"),
                 "bus": ("zenoh", "free_port", "open_session", "InProcessLine", "build_station", "run_demo_unit")}
#: The record database's parameter that talks to the session's PostgreSQL server (a real server on loopback).
SERVER_BACKENDS = frozenset({"postgresql"})
#: Tests of these tiers run on one xdist worker, one after the other: each drives a line in real time, and two
#: of them side by side on two cores stretch each other's segments.
REALTIME_GROUP = "realtime"
_REALTIME_TIERS = frozenset({"process"})


def _module_tier(module: ModuleType | None) -> str:
    names = vars(module) if module is not None else {}
    for tier, used in _MODULE_NAMES.items():
        if any(n in names for n in used):
            return tier
    return "unit"


def tier_of(item: pytest.Item) -> str:
    """The tier of a test: the highest of its own tier marker (a module that runs a line through a command says
    so), what its fixtures use and what its module uses."""
    marked = [t for t in TIERS if item.get_closest_marker(t) is not None]
    fixtures = set(getattr(item, "fixturenames", ()))
    by_module = _module_tier(getattr(item, "module", None))
    callspec = getattr(item, "callspec", None)
    on_server = callspec is not None and callspec.params.get("record_db") in SERVER_BACKENDS
    by_fixture = "bus" if fixtures & BUS_FIXTURES or on_server or "postgres_url" in fixtures else "unit"
    return max([*marked, by_module, by_fixture], key=TIERS.index)


def _module_fixture_group(item: pytest.Item) -> str | None:
    """The tests that use one making of a fixture made once per module (Monte-Carlo figures, a served line) stay
    on one xdist worker, or each worker would make it again: the module, and the parameter of each such
    fixture that has one (each Monte-Carlo case is made once, on one worker). None if the test uses none."""
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs if info is not None else {}
    shared = sorted(name for name, d in defs.items() if d and d[-1].scope in ("module", "package"))
    if not shared:
        return None
    callspec = getattr(item, "callspec", None)
    params = callspec.indices if callspec is not None else {}
    chosen = [f"{name}={params[name]}" for name in shared if name in params]
    # no brackets in a group name: xdist takes a name ending in "]" for a test's parameters
    return item.nodeid.split("::")[0] + "".join(f":{c}" for c in chosen)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        tier = tier_of(item)
        if item.get_closest_marker(tier) is None:
            item.add_marker(getattr(pytest.mark, tier))
        if item.get_closest_marker("xdist_group") is not None:
            continue
        if tier in _REALTIME_TIERS:
            item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))
        elif (group := _module_fixture_group(item)) is not None:
            item.add_marker(pytest.mark.xdist_group(group))


# -- ports ----------------------------------------------------------------------------------------------------
#: Ports handed out below the kernel's ephemeral range (32768 and up), so that no outgoing connection of another
#: test takes one between its test binding it and the router listening on it; each xdist worker has its band.
_PORT_BASE = 20000
_PORT_BAND = 1500
_port_lock = threading.Lock()
_port_next = 0


def _worker_index() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    digits = worker.removeprefix("gw")
    return int(digits) if digits.isdigit() else 0


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--honesty-dir", default=None,
                     help="keep the honesty suite's simulated units in this directory and reuse them")


def free_port() -> int:
    """A loopback port free now, from this worker's own band: two workers never hand out the same one."""
    global _port_next
    low = _PORT_BASE + (_worker_index() % 8) * _PORT_BAND
    with _port_lock:
        for _ in range(_PORT_BAND):
            port = low + _port_next
            _port_next = (_port_next + 1) % _PORT_BAND
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    continue
                return port
    raise RuntimeError(f"no free loopback port in {low}..{low + _PORT_BAND - 1}")


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router() -> Iterator[str]:
    """A router session listening on ``tcp/127.0.0.1:<free port>``; yields its endpoint."""
    endpoint = free_endpoint()
    session = open_session(BusConfig(mode="router", listen=[endpoint]))
    yield endpoint
    session.close()


@pytest.fixture
def client(router: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Open client sessions to the router; all are closed at the end of the test."""
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = open_session(BusConfig(connect=[router]))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()


# -- solvers --------------------------------------------------------------------------------------------------
class SharedFits:
    """One field and one gyro fitter for every test of the session: each NLP shape is built once. Fits are
    taken one at a time (a CasADi solver keeps the stats of its last call), as two solvers of one test may
    fit at once."""

    def __init__(self) -> None:
        self.field = FieldFitter()
        self.gyro = GyroFitter()
        self.lock = threading.Lock()

    def batch(self, settings: FitSettings) -> BatchFitter:
        """A batch fitter with ``settings`` on the shared solvers."""
        return _SharedBatchFitter(settings, self)


class _SharedBatchFitter(BatchFitter):
    def __init__(self, settings: FitSettings, shared: SharedFits) -> None:
        super().__init__(settings)
        self.field, self.gyro = shared.field, shared.gyro
        self._shared_lock = shared.lock

    def warm(self, n_poses: int, batch: int) -> None:
        with self._shared_lock:
            super().warm(n_poses, batch)

    def fit(self, datasets: list[UnitDataset], limits: list[Limits] | None = None) -> list[UnitFit]:
        with self._shared_lock:
            return super().fit(datasets, limits)


@pytest.fixture(scope="session")
def shared_fits() -> SharedFits:
    return SharedFits()


@pytest.fixture
def fitter_for(shared_fits: SharedFits) -> Callable[[FitSettings], Any]:
    """``fitter_for(settings)``: a batch fitter on the session's solvers, for a solver service under test."""
    return shared_fits.batch


# -- the record database --------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[postgres.Cluster]:
    """One throw-away PostgreSQL cluster for the session (each xdist worker its own): ``tests.postgres``."""
    bindir = postgres.find_bindir()
    if bindir is None:
        if postgres.required():
            pytest.fail(f"PostgreSQL's server programs are not installed and {postgres.REQUIRE_ENV}=1 asks for "
                        f"them; {postgres.INSTALL_HINT}")
        pytest.skip(f"PostgreSQL's server programs (initdb, pg_ctl) are not installed; {postgres.INSTALL_HINT}")
    failures: list[str] = []
    for _ in range(3):  # a port free when it was chosen may be taken before the server listens on it
        try:
            cluster = postgres.Cluster.start(bindir, free_port())
            break
        except RuntimeError as exc:
            failures.append(str(exc))
    else:
        pytest.fail("the test session's PostgreSQL did not start: " + " | ".join(failures))
    yield cluster
    cluster.stop()


@pytest.fixture
def postgres_url(postgres_cluster: postgres.Cluster) -> Iterator[str]:
    """A new empty database on the session's cluster, dropped after the test."""
    url, drop = postgres_cluster.create_database()
    yield url
    drop()


@pytest.fixture(params=["sqlite", "postgresql"])
def record_db(request: pytest.FixtureRequest) -> RecordDb:
    """The back-end a results test runs on: each such test runs on both."""
    if request.param == "sqlite":
        return RecordDb("sqlite", None)
    return RecordDb("postgresql", request.getfixturevalue("postgres_url"))
