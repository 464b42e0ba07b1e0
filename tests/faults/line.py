"""The multi-process line under faults: router, solver, results service and simulated stations, each its own
process started from the deploy/ files, and the account of what became of every run they started."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.results.store import INDEX_FILE, RECORD_FILE, ResultStore
from shared.wire.keys import LineKeys
from tests.conftest import free_port
from tests.deploy.procs import Proc, copy_deploy, sim_station

#: How long a station waits for the solver's report on a run before it logs the run as not filed.
REPORT_TIMEOUT_S = 40.0
#: Longest wait for one simulated run to end (about 10 s on a quiet machine).
RUN_TIMEOUT_S = 180.0

#: Sample blocks a second the router lets through from a station whose blocks it drops (a station sends
#: about 30 per slot).
PASSED_HZ = 2.0
KEYS = LineKeys("line-a")

_STARTED = re.compile(r"run (\S+) started: units (.+)$")
#: A station's log line when its run starts.
STARTED = r"run \S+ started"
#: A station's word that a run was not filed: aborted, not fitted or filed, or no final report in time.
_STATION_REASON = re.compile(r"run (\S+?):? (?:aborted: |was not (?:fitted|filed): |(?:no|only an? '?\w+'?) report "
                             r"from the solver)(.*)$")
_SOLVER_REASON = re.compile(r"run (\S+) (?:of station \S+ )?not fitted: (.*)$")
_STORED = re.compile(r"stored (\S+) (\S+) \(")


@dataclass(frozen=True)
class Started:
    """A run a station started, by its log: the station, the run's id and its units' serials."""

    station: str
    run_id: str
    serials: list[str]


@dataclass
class Outcome:
    """One fault's row: runs the stations started and what became of them.

    ``filed``: every unit of the run has its record; ``aborted``: not filed, with the reason logged by the
    station (aborted, not fitted, no report) or, for a station killed mid-run, by the solver; ``lost``:
    neither; ``duplicated``: a unit's run stored more than once; ``half_written``: temporary folders left,
    unit folders without a record, files that differ from the index (``linecal results verify``)."""

    fault: str
    expected: int = 0
    filed: int = 0
    aborted: int = 0
    lost: int = 0
    duplicated: int = 0
    half_written: int = 0
    others_ok: bool | None = None
    note: str = ""
    problems: list[str] = field(default_factory=list)
    #: Why each run counted in ``aborted`` was not filed, by run id.
    reasons: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @property
    def meets_target(self) -> bool:
        return self.lost == 0 and self.duplicated == 0 and self.half_written == 0 and self.others_ok is not False


def dropping_router(port: int, stations: tuple[str, ...], passed_hz: float) -> dict[str, object]:
    """A router's configuration on ``tcp/127.0.0.1:<port>`` that passes at most ``passed_hz`` of each of
    ``stations``' sample blocks a second to its subscribers (Zenoh's downsampling, egress)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
        "downsampling": [{"id": f"drop-{name}-samples", "messages": ["put"], "flows": ["egress"],
                          "rules": [{"key_expr": KEYS.station(name, "samples"), "freq": passed_hz}]}
                         for name in stations],
    }


class Line:
    """A line on loopback from a copy of deploy/ in ``tmp``; every process it starts is stopped by ``close``."""

    def __init__(self, tmp: Path, time_scale: float = 20.0) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.deploy = copy_deploy(tmp, self.port)
        self.out = tmp / "state" / "results"
        self.time_scale = time_scale
        self.procs: list[Proc] = []
        self.stations: dict[str, list[Proc]] = {}  # every process of a station, restarts included
        self.router: Proc | None = None
        self.results: Proc | None = None
        self.solver: Proc | None = None

    # -- processes -----------------------------------------------------------------------------------
    def _start(self, proc: Proc) -> Proc:
        self.procs.append(proc)
        return proc

    def start_router(self, drop_samples_of: tuple[str, ...] = (), passed_hz: float = PASSED_HZ) -> Proc:
        """The router from the deploy file, or, with ``drop_samples_of``, one that passes at most ``passed_hz``
        of those stations' sample blocks a second to the solver (Zenoh's downsampling, egress): blocks
        dropped on the way."""
        config = self.deploy / "router.json5"
        if drop_samples_of:
            config = self.deploy / "router-drops.json5"
            config.write_text(json.dumps(dropping_router(self.port, drop_samples_of, passed_hz)))
        self.router = self._start(Proc("router", "--config", str(config), name="router"))
        self.router.wait_for("router ready")
        return self.router

    def start_results(self, wait: bool = True) -> Proc:
        self.results = self._start(Proc("results", "--config", str(self.deploy / "results.toml"), name="results"))
        if wait:
            self.results.wait_for("results service ready")
        return self.results

    def start_solver(self, wait: bool = True) -> Proc:
        self.solver = self._start(Proc("solver", "--config", str(self.deploy / "solver.toml"), name="solver"))
        if wait:
            self.solver.wait_for(r"solver \S+ ready")
        return self.solver

    def start_server(self) -> None:
        self.start_router()
        self.start_results(wait=False)
        self.start_solver(wait=False)
        assert self.results is not None and self.solver is not None
        self.results.wait_for("results service ready")
        self.solver.wait_for(r"solver \S+ ready")

    def restart(self, proc: Proc) -> Proc:
        again = self._start(proc.again())
        for name in ("router", "results", "solver"):
            if getattr(self, name) is proc:
                setattr(self, name, again)
        for procs in self.stations.values():
            if proc in procs:
                procs.append(again)
        return again

    def station(self, name: str, seed: int, runs: int = 1, sim_extra: str = "", routine: str | None = None,
                batch_file: Path | None = None, report_timeout_s: float = REPORT_TIMEOUT_S) -> Proc:
        """A simulated station (seed ``seed``) running ``runs`` batches (0: until stopped) of ``routine`` (a
        file of deploy/; the station file's own when None), its batches from ``batch_file`` if given (the
        operator's file, ``--serials-file``), else the simulator's own units."""
        path = sim_station(self.deploy, name, seed)
        text = re.sub(r"time_scale = [\d.]+", f"time_scale = {self.time_scale}", path.read_text())
        if sim_extra:
            text = text.replace("[simulator]\n", f"[simulator]\n{sim_extra}\n")
        if routine is not None:
            text = re.sub(r'routine_file = "[^"]*"', f'routine_file = "{routine}"', text)
        path.write_text(text)
        batches = ["--serials-file", str(batch_file)] if batch_file is not None else []
        # --state-dir as a station PC has its state directory: its retained runs survive a kill
        proc = self._start(Proc("station", "--config", str(path), "--runs", str(runs), "--report-timeout-s",
                                str(report_timeout_s), "--state-dir", str(self.tmp / "state"), *batches, name=name))
        self.stations.setdefault(name, []).append(proc)
        return proc

    def two_stations(self, started: bool = True) -> list[Proc]:
        """The two stations of most faults, sim-01 and sim-02 (seeds 1 and 2), one batch each; with
        ``started``, once both runs started."""
        stations = [self.station("sim-01", 1), self.station("sim-02", 2)]
        for st in stations if started else []:
            st.wait_for(STARTED)
        return stations

    def wait_stations(self, names: list[str] | None = None) -> dict[str, int]:
        """Exit codes of the last process of each station, once each has ended by itself."""
        return {n: self.stations[n][-1].exit_code(RUN_TIMEOUT_S + REPORT_TIMEOUT_S)
                for n in (names or list(self.stations))}

    def close(self) -> dict[str, int]:
        return {p.name: p.stop() for p in reversed(self.procs)}

    # -- the account ---------------------------------------------------------------------------------
    def _lines(self, procs: list[Proc]) -> list[str]:
        return [line for p in procs for line in p.lines]

    def started(self) -> list[Started]:
        """Every run a station started, by the stations' logs (the processes killed included)."""
        return [Started(name, m.group(1), [s.strip() for s in m.group(2).split(",")])
                for name, procs in self.stations.items() for line in self._lines(procs)
                if (m := _STARTED.search(line)) is not None]

    def reasons(self) -> dict[str, str]:
        """Why a run was not filed, by run id: the station's word (aborted, not fitted or filed, no final
        report), else the solver's (not fitted)."""
        solver_lines = self._lines([p for p in self.procs if p.args[:1] == ("solver",)])
        found = {m.group(1): m.group(2) for line in solver_lines if (m := _SOLVER_REASON.search(line))}
        for procs in self.stations.values():
            found.update({m.group(1): m.group(2) for line in self._lines(procs) if (m := _STATION_REASON.search(line))})
        return found

    def filed(self, run: Started) -> bool:
        """Every unit of the run has its record."""
        return all((self.out / s / run.run_id / RECORD_FILE).is_file() for s in run.serials)

    def account(self, fault: str, others: list[str], note: str = "") -> Outcome:
        """What became of every run a station started (call once the services are stopped)."""
        result = Outcome(fault, note=note)
        reasons = self.reasons()
        others_filed = True
        for run in self.started():
            result.expected += 1
            if self.filed(run):
                result.filed += 1
                continue
            if run.station in others:
                others_filed = False
            if run.run_id in reasons:
                result.aborted += 1
                result.reasons[run.run_id] = reasons[run.run_id]
                result.problems.append(f"not filed: run {run.run_id} of {run.station}: {reasons[run.run_id]}"[:300])
            else:
                result.lost += 1
                result.problems.append(f"lost: run {run.run_id} of {run.station} (units {', '.join(run.serials)})")
        result.others_ok = others_filed if others else None
        stored = [m.groups() for line in self._lines([p for p in self.procs if p.args[:1] == ("results",)])
                  if (m := _STORED.search(line))]
        result.duplicated = len(stored) - len(set(stored))
        half = [str(p.relative_to(self.out)) for p in self.out.glob("*/.*") if p.is_dir()]
        half += [str(p.relative_to(self.out)) for p in self.out.glob("*/*")
                 if p.is_dir() and not p.name.startswith(".") and not (p / RECORD_FILE).is_file()]
        if (self.out / INDEX_FILE).is_file():
            store = ResultStore(self.out, create=False)
            try:
                half += [f"{p.kind}: {p.path}" for p in store.verify().problems]
                rows = store.list()
            finally:
                store.close()
            result.duplicated += len(rows) - len({(r.unit_serial, r.run_id) for r in rows})
        result.half_written = len(half)
        result.problems += [f"half-written: {h}" for h in half]
        return result
