"""The multi-process line under faults: router, solver, results service and simulated stations, each its own
process started from the deploy/ files, and the account of what became of every run they started."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.results.store import INDEX_FILE, RECORD_FILE, ResultStore
from tests.conftest import free_port
from tests.deploy.procs import Proc, copy_deploy, sim_station

#: How long a station waits for the solver's report on a run before it logs the run as not filed.
REPORT_TIMEOUT_S = 40.0
#: Longest wait for one simulated run to end (about 10 s on a quiet machine).
RUN_TIMEOUT_S = 180.0

_STARTED = re.compile(r"run (\S+) started: units (.+)$")
#: A station's log line when its run starts.
STARTED = r"run \S+ started"
#: A station's word that a run was not filed: aborted, not fitted or filed, or no final report in time.
_STATION_REASON = re.compile(r"run (\S+?):? (?:aborted: |was not (?:fitted|filed): |(?:no|only an? '?\w+'?) report "
                             r"from the solver)(.*)$")
_SOLVER_REASON = re.compile(r"run (\S+) (?:of station \S+ )?not fitted: (.*)$")
_STORED = re.compile(r"stored (\S+) (\S+) \(")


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

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @property
    def meets_target(self) -> bool:
        return self.lost == 0 and self.duplicated == 0 and self.half_written == 0 and self.others_ok is not False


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

    def start_router(self) -> Proc:
        self.router = self._start(Proc("router", "--config", str(self.deploy / "router.json5"), name="router"))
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

    def station(self, name: str, seed: int, runs: int = 1, sim_extra: str = "") -> Proc:
        path = sim_station(self.deploy, name, seed)
        text = re.sub(r"time_scale = [\d.]+", f"time_scale = {self.time_scale}", path.read_text())
        if sim_extra:
            text = text.replace("[simulator]\n", f"[simulator]\n{sim_extra}\n")
        path.write_text(text)
        # --state-dir as a station PC has its state directory: its retained runs survive a kill
        proc = self._start(Proc("station", "--config", str(path), "--runs", str(runs), "--report-timeout-s",
                                str(REPORT_TIMEOUT_S), "--state-dir", str(self.tmp / "state"), name=name))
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

    def account(self, fault: str, others: list[str], note: str = "") -> Outcome:
        """What became of every run a station started (call once the services are stopped)."""
        result = Outcome(fault, note=note)
        solver_lines = self._lines([p for p in self.procs if p.args[:1] == ("solver",)])
        solver_reasons = {m.group(1): m.group(2) for line in solver_lines if (m := _SOLVER_REASON.search(line))}
        others_filed = True
        for name, procs in self.stations.items():
            lines = self._lines(procs)
            reasons = {m.group(1): m.group(2) for line in lines if (m := _STATION_REASON.search(line))}
            for line in lines:
                if (m := _STARTED.search(line)) is None:
                    continue
                run_id, serials = m.group(1), [s.strip() for s in m.group(2).split(",")]
                result.expected += 1
                if all((self.out / s / run_id / RECORD_FILE).is_file() for s in serials):
                    result.filed += 1
                    continue
                if name in others:
                    others_filed = False
                if run_id in reasons or run_id in solver_reasons:
                    result.aborted += 1
                    result.problems.append(f"not filed: run {run_id} of {name}: "
                                           f"{reasons.get(run_id) or solver_reasons.get(run_id)}"[:300])
                else:
                    result.lost += 1
                    result.problems.append(f"lost: run {run_id} of {name} (units {', '.join(serials)})")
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
