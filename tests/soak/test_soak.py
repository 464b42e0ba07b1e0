"""The chaos soak: 16 simulated stations run batch after batch of the line's shortest routine while faults
land at random times from a seeded schedule (``tests.soak.schedule``): router restarts, ``kill -9`` of the
solver, the results service and stations (each started again as a service manager would), sample blocks
dropped by the router, a full results disk for a while. Every run the stations started must end filed, or,
where its units were never measured (a station killed in its routine), with the reason stated; none may be
lost, filed twice or left half-written, and no service's memory may grow by more than 20 % from the first
to the last tenth of the soak.

Bounded in wall time: the batches stop at ``FEED_UNTIL_S`` at the latest, the line then has ``DRAIN_S`` to
file what is in flight (``make test-soak`` stops the whole within 10 minutes)."""

from __future__ import annotations

import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.deploy.procs import Proc
from tests.faults.line import Line, Started
from tests.faults.mounts import fill, tmpfs
from tests.soak.conftest import CACHE_KEY
from tests.soak.feeder import Feeder
from tests.soak.memory import Memory
from tests.soak.schedule import Step, draw
from tests.soak.table import Soak

#: The schedule's seed (``LINECAL_SOAK_SEED`` to draw another one).
SEED = int(os.environ.get("LINECAL_SOAK_SEED", "2718"))
STATIONS = [f"sim-{i:02d}" for i in range(1, 17)]
SLOTS = [0, 1]
#: The shipped routine with the most runs in the time (22.6 s on the station's clock).
ROUTINE = "routine-30s.toml"
#: The window the faults land in, seconds from the soak's start.
WINDOW_S = 240.0
#: The runs the soak must see, at least; batches go on after the window until this many started ...
MIN_RUNS = 100
#: ... and stop this long after the soak's start whatever the count (the wall-time bound holds at load).
FEED_UNTIL_S = 330.0
#: How long the line has, once the batches stop, to file the runs in flight.
DRAIN_S = 150.0
#: How long a station waits for its run's final report (a fault may hold it up: a full disk, a solver down).
REPORT_TIMEOUT_S = 90.0
#: The results disk: every record of the soak and room to spare (one unit with its plots: about 0.5 MiB).
DISK_BYTES = 512 * 1024 * 1024
#: Most a service's resident memory may grow from the soak's first tenth to its last.
MEMORY_GROWTH_MAX = 0.20
#: The solver's word that it asks a station's retention for the parts of a run it lacks.
HOLES_ASKED = re.compile(r"run (\S+) of station \S+: its station sent \d+ message")
#: What a process logs when the disk is full.
FULL = "No space left on device"
#: A run not filed is allowed only for these reasons: its units were never measured whole, because its
#: station was killed during the routine (the station started again says so, or the solver does).
NEVER_MEASURED = re.compile(r"the station was started again during the run's routine|"
                            r"it restarted during the run and keeps")


class Chaos:
    """Does the schedule's steps to the line, keeping what lasts: the stations whose blocks the router
    drops, the file that fills the results disk."""

    def __init__(self, line: Line, disk: Path) -> None:
        self.line = line
        self.disk = disk
        self.dropping: set[str] = set()
        self.filler: Path | None = None
        self.done: list[str] = []
        self.kills = 0

    def _router_again(self) -> None:
        assert self.line.router is not None
        self._kill(self.line.router)
        self.line.start_router(drop_samples_of=tuple(sorted(self.dropping)))

    def _kill(self, proc: Proc) -> None:
        proc.kill9()
        self.kills += 1

    def do(self, step: Step, soak_s: float) -> None:
        line = self.line
        if step.fault == "router restart":
            self._router_again()
        elif step.fault == "solver kill -9":
            assert line.solver is not None
            self._kill(line.solver)
            line.restart(line.solver)
        elif step.fault == "results kill -9":
            assert line.results is not None
            self._kill(line.results)
            line.restart(line.results)
        elif step.fault == "station kill -9":
            victim = line.stations[step.targets[0]][-1]
            self._kill(victim)
            line.restart(victim)
        elif step.fault == "blocks dropped":
            self.dropping = (self.dropping | set(step.targets) if step.phase == "begin"
                             else self.dropping - set(step.targets))
            self._router_again()
        elif step.fault == "results disk full":
            if step.phase == "begin":
                self.filler = fill(self.disk)
            elif self.filler is not None:
                self.filler.unlink()
                self.filler = None
        else:
            raise AssertionError(f"no such fault: {step.fault}")
        self.done.append(f"{soak_s:.1f} s: {step.describe()} (drawn for {step.at_s:.1f} s)")


def _pids(line: Line) -> dict[str, list[int]]:
    found: dict[str, list[int]] = {}
    for name in ("router", "solver", "results"):
        proc = getattr(line, name)
        if proc is not None and proc.p.poll() is None:
            found[name] = [proc.p.pid]
    found["station (mean of 16)"] = [procs[-1].p.pid for procs in line.stations.values()
                                     if procs[-1].p.poll() is None]
    return found


def _pending(line: Line) -> list[Started]:
    """Runs not filed that have no final word yet (none, or only a station's wait for the report run out)."""
    reasons = line.reasons()
    return [r for r in line.started() if not line.filed(r)
            and (r.run_id not in reasons or "report from the solver" in reasons[r.run_id])]


@dataclass
class Soaked:
    """The soak's account (``table``), the runs still in flight when the drain ran out, the reasons of the
    runs not filed whose units were measured, and each service's memory by tenth (MiB)."""

    table: Soak
    pending: list[Started]
    other_reasons: dict[str, str]
    tenths: dict[str, tuple[float, float]]
    #: The services' last lines (``_service_tails``), for a failure's message.
    tails: str = ""


#: The services whose logs a failure shows, and how much of each.
SERVICES = ("router", "solver", "results")
TAIL_LINES = 25
TAIL_STARTS = 2


def _service_tails(line: Line) -> str:
    """The last lines each service logged in its latest starts (the soak kills and starts them again): what
    the services made of a run that a failed assertion names."""
    parts = []
    for service in SERVICES:
        starts = [p for p in line.procs if p.name.split()[0] == service][-TAIL_STARTS:]
        for p in starts:
            parts.append(f"--- {p.name}: its last {min(len(p.lines), TAIL_LINES)} lines\n"
                         + "\n".join(p.lines[-TAIL_LINES:]))
    return "\n".join(parts)


def _soak(line: Line) -> Soaked:
    begun = time.monotonic()
    steps = draw(SEED, WINDOW_S, STATIONS)
    tick = threading.Event()  # never set: the soak's clock waits on it, a poll with a timeout
    with tmpfs(line.out, DISK_BYTES) as disk:
        line.start_server()
        batches = Feeder(line.tmp / "batches", STATIONS, SLOTS)
        batches.start()
        for i, name in enumerate(STATIONS):
            line.station(name, i + 1, runs=0, routine=ROUTINE, batch_file=batches.path(name),
                         report_timeout_s=REPORT_TIMEOUT_S)
        for name in STATIONS:  # the soak starts once every station has a run filed: each process is warm
            line.stations[name][-1].wait_for(r"run \S+ fitted: .*every unit filed", timeout_s=240)
        memory = Memory(lambda: _pids(line))
        memory.start()
        start = time.monotonic()
        chaos = Chaos(line, disk)
        for step in steps:
            while (left_s := step.at_s - (time.monotonic() - start)) > 0:
                tick.wait(min(left_s, 1.0))
            chaos.do(step, time.monotonic() - start)
        while (time.monotonic() - start < WINDOW_S
               or len(line.started()) < MIN_RUNS) and time.monotonic() - start < FEED_UNTIL_S:
            tick.wait(1.0)
        batches.stop()
        fed_s = time.monotonic() - start
        deadline = time.monotonic() + DRAIN_S
        while (pending := _pending(line)) and time.monotonic() < deadline:
            tick.wait(1.0)
        memory.stop()
        line.close()
        outcome = line.account("chaos soak", others=[])
    tenths = memory.tenths(fed_s)
    anonymous = memory.tenths(fed_s, anonymous=True)
    said = [ln for proc in line.procs for ln in proc.lines]
    # that the faults took hold: the holes the router made were asked of the stations, the full disk was felt,
    # and how many processes were killed (each started again at once)
    holed = {m.group(1) for ln in said if (m := HOLES_ASKED.search(ln))}
    took = {"runs with blocks asked again of their station": len(holed),
            "lines logged on the full disk (No space left on device)": sum(FULL in ln for ln in said),
            "processes killed and started again": chaos.kills}
    never_measured = {r: why for r, why in outcome.reasons.items() if NEVER_MEASURED.search(why)}
    other = {r: why for r, why in outcome.reasons.items() if r not in never_measured}
    table = Soak(seed=SEED, stations=len(STATIONS), routine=ROUTINE, window_s=WINDOW_S, fed_s=round(fed_s, 1),
                 wall_s=round(time.monotonic() - begun, 1), runs=outcome.expected, filed=outcome.filed,
                 never_measured=len(never_measured), other_reason=len(other), lost=outcome.lost,
                 duplicated=outcome.duplicated, half_written=outcome.half_written,
                 memory_mib={k: (round(a, 1), round(b, 1), round(anonymous[k][0], 1), round(anonymous[k][1], 1))
                             for k, (a, b) in tenths.items()},
                 faults=chaos.done, took=took, problems=outcome.problems[:40], memory_by_process=memory.by_pid)
    return Soaked(table, pending, other, tenths, _service_tails(line))


@pytest.fixture(scope="module")
def soaked(tmp_path_factory: pytest.TempPathFactory, pytestconfig: pytest.Config) -> Iterator[Soaked]:
    """The soak, run once for the module's tests; its table is filed in pytest's cache whatever they find."""
    line = Line(tmp_path_factory.mktemp("soak"))
    try:
        done = _soak(line)
    finally:
        line.close()
    pytestconfig.cache.set(CACHE_KEY, done.table.as_dict())
    yield done


def test_every_run_is_filed_or_ends_with_its_reason(soaked: Soaked) -> None:
    t = soaked.table
    logs = "\n\nthe services' logs:\n" + soaked.tails
    assert not soaked.pending, f"runs still in flight after the drain: {soaked.pending}{logs}"
    assert t.runs >= MIN_RUNS, f"{t}{logs}"
    assert t.lost == 0 and t.duplicated == 0 and t.half_written == 0, f"{t.problems}{logs}"
    assert t.filed + t.never_measured == t.runs, f"{t.problems}{logs}"
    assert t.took["runs with blocks asked again of their station"] > 0, t.took
    assert t.took["lines logged on the full disk (No space left on device)"] > 0, t.took
    # a run not filed is one whose units were never measured whole, and says so
    assert not soaked.other_reasons, f"{soaked.other_reasons}{logs}"


def test_no_service_memory_grows(soaked: Soaked) -> None:
    grown = {k: (a, b) for k, (a, b) in soaked.tenths.items() if b > (1 + MEMORY_GROWTH_MAX) * a}
    assert not grown, f"memory grew over {MEMORY_GROWTH_MAX:.0%} (MiB, first tenth -> last): {grown}"
