"""A whole line in one process: router, results service, solver and simulated stations on loopback.

Used by ``linecal demo``, the integration tests and the line benchmark; every part is the real one
(real Zenoh sessions through a real router, the real drivers on simulated hardware).

Two modes:

- batch (default): ``add_station`` builds simulated stations, ``run_all`` runs each once, in parallel,
  with serials the simulator makes up;
- serve (``InProcessLine(out, serve=True)``): every station added stays up and idle, answering the bus
  commands of ``shared.wire.commands`` (start, abort, home, jog) as ``linecal station --commands`` does,
  and runs each batch a start command gives it, until the line is closed. A console (or a test) connects
  a client session to ``line.endpoint`` (or takes one from ``line.session()``), sends commands to
  ``line.line`` / a station id with ``send_command`` (or ``line.send``), and watches the stations'
  ``state`` (``line.monitor.states``) and the solver's reports (``line.monitor.reports``);
  ``line.commands[sid].outcomes`` holds each finished run of a station. ``run_all`` is refused there.

``line.stations`` maps station id -> ``stations.runner.Station`` (its agent, its simulated world) in
both modes.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from linecal.netutil import free_loopback_endpoint
from services.results.service import ResultsConfig, ResultsService
from services.solver.fitting import BatchFitter, FitSettings
from services.solver.service import SolverConfig, SolverService
from shared.atomic import write_text_atomic
from shared.bus import BusConfig, open_session
from shared.errors import ConfigError
from shared.product import builtin_path
from shared.wire.commands import AbortCommand, CommandReply, HomeCommand, JogCommand, StartCommand, send_command
from shared.wire.keys import LineKeys
from shared.wire.messages import GimbalState
from shared.wire.results import RunReport
from stations.agent import RunOutcome
from stations.commands import StationCommands
from stations.config import MaestroConfig, SlotConfig, StationConfig
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.runner import Station, build_station
from stations.sim.faults import Fault
from stations.sim.truth import calibration_truth
from stations.sim.world import SimConfig

log = logging.getLogger("linecal.demo")


def sim_station_config(name: str, line: str, endpoint: str, slots: int, time_scale: float, seed: int,
                       faults: Sequence[Fault] = (), simulator: SimConfig | None = None,
                       routine_file: Path | None = None) -> StationConfig:
    """A simulated gimbal with ``slots`` IMUs, alternating line and framed adapters, and the given faults;
    ``simulator`` sets the rest of its ``[simulator]`` section (default: ``SimConfig``'s); ``routine_file`` its
    routine (default: the report's)."""
    sim = (simulator or SimConfig()).model_copy(update={"time_scale": time_scale, "seed": seed,
                                                        "faults": list(faults)})
    return StationConfig(
        station=name, line=line, bus=BusConfig(connect=[endpoint]),
        maestro=MaestroConfig(port=f"linecalsim://{name}/maestro", timeout_s=1.0),
        slots=[SlotConfig(slot=i, port=f"linecalsim://{name}/imu{i}",
                          adapter=LineFormat() if i % 2 == 0 else FrameFormat()) for i in range(slots)],
        simulator=sim,
        product_file=builtin_path("sim-imu"),
        routine_file=routine_file,
    )


@dataclass
class LineMonitor:
    """What an operator sees: the latest state of each station and the solver's run reports."""

    states: dict[str, GimbalState] = field(default_factory=dict)
    reports: queue.Queue[RunReport] = field(default_factory=queue.Queue)

    def on_state(self, sample: zenoh.Sample) -> None:
        with suppress(ValueError):
            st = GimbalState.model_validate_json(sample.payload.to_bytes())
            self.states[st.station] = st

    def on_report(self, sample: zenoh.Sample) -> None:
        with suppress(ValueError):
            self.reports.put(RunReport.model_validate_json(sample.payload.to_bytes()))


class InProcessLine:
    """Router, results service, solver and simulated stations in this process (see the module's text).
    ``serve``: the stations wait for start commands on the bus instead of ``run_all``; ``endpoint``: the
    router's (default: a free loopback port); ``fitter_for``: makes the solver's fitter for the line's fit
    settings, on solvers built before (default: the solver builds its own); ``solver``: the solver's other
    settings (its line and fit are the line's); ``results_settings``: the results service's other settings (its
    line, directory, plots and fields are the line's)."""

    def __init__(self, out: Path, line: str = "demo", fit: FitSettings | None = None, plots: bool = True,
                 results: bool = True, solver: SolverConfig | None = None, serve: bool = False,
                 endpoint: str | None = None, fitter_for: Callable[[FitSettings], BatchFitter] | None = None,
                 results_settings: ResultsConfig | None = None) -> None:
        self.line = line
        self.serve = serve
        #: Serve mode: each station's command handler (its ``outcomes`` queue holds the finished runs).
        self.commands: dict[str, StationCommands] = {}
        self._stop = threading.Event()
        self._loops: list[threading.Thread] = []
        self._client: zenoh.Session | None = None
        self.endpoint = endpoint or free_loopback_endpoint()
        self.keys = LineKeys(line)
        self._sessions: list[zenoh.Session] = []
        self.router = open_session(BusConfig(mode="router", listen=[self.endpoint]))
        self.fit = fit or FitSettings()
        self.out = out
        self.plots = plots
        self.results_settings = results_settings or ResultsConfig()
        self.results: ResultsService | None = None
        if results:
            self.start_results()
        settings = solver or SolverConfig(grace_s=3.0)
        self.solver = SolverService(self.session(), settings.model_copy(update={"line": line, "fit": self.fit}),
                                    fitter_for(self.fit) if fitter_for is not None else None)
        self.monitor = LineMonitor()
        mon = self.session()
        self._subs = [mon.declare_subscriber(self.keys.all_stations("state"), self.monitor.on_state),
                      mon.declare_subscriber(f"{self.keys.base}/solver/reports", self.monitor.on_report)]
        self.stations: dict[str, Station] = {}

    def session(self) -> zenoh.Session:
        s = open_session(BusConfig(connect=[self.endpoint]))
        self._sessions.append(s)
        return s

    def start_results(self) -> ResultsService:
        self.results = ResultsService(self.session(), self.results_settings.model_copy(update={
            "line": self.line, "out": self.out, "plots": self.plots, "accel_field": self.fit.accel_field,
            "mag_field": self.fit.mag_field}))
        return self.results

    def add_station(self, name: str, slots: int, time_scale: float, seed: int, faults: Sequence[Fault] = (),
                    simulator: SimConfig | None = None, routine_file: Path | None = None) -> Station:
        """A simulated station on the line; in serve mode it then waits, idle, for start commands.
        ``simulator``: the station's simulator settings other than the time scale, seed and faults;
        ``routine_file``: its routine (default: the report's)."""
        st = build_station(sim_station_config(name, self.line, self.endpoint, slots, time_scale, seed, faults,
                                              simulator, routine_file))
        self.stations[name] = st
        if self.serve:
            try:
                cmds = StationCommands(st, accept_start=True)
            except BaseException:
                st.close()
                raise
            self.commands[name] = cmds
            loop = threading.Thread(target=cmds.serve, args=(self._stop,), name=f"station {name} batches",
                                    daemon=True)
            loop.start()
            self._loops.append(loop)
        return st

    def send(self, sid: str, command: StartCommand | AbortCommand | HomeCommand | JogCommand,
             timeout_s: float = 5.0) -> CommandReply:
        """Send a command to station ``sid`` over the bus, as a console does (one client session, kept)."""
        if self._client is None:
            self._client = self.session()
        return send_command(self._client, self.line, sid, command, timeout_s)

    def sim_truth(self) -> dict[str, dict[str, Any]]:
        """The simulator's true eq. 1 parameters of every unit of the latest runs, by unit serial, in
        calibration.json's terms (``stations.sim.truth.calibration_truth``)."""
        out: dict[str, dict[str, Any]] = {}
        for st in self.stations.values():
            if st.world is not None:
                for slot, serial in st.serials.items():
                    out[serial] = calibration_truth(st.world.truth[slot])
        return out

    def write_sim_truth(self, path: Path) -> None:
        """``sim_truth`` as one JSON object, written atomically."""
        write_text_atomic(path, json.dumps(self.sim_truth(), indent=1) + "\n")

    def run_all(self, run_index: int = 0, close_after: bool = False) -> dict[str, RunOutcome]:
        """Run every station once, in parallel; returns each station's outcome."""
        if self.serve:
            raise ConfigError("run_all is for the batch mode: in serve mode the stations run the batches that "
                              "start commands give them (send_command or line.send)")
        outcomes: dict[str, RunOutcome] = {}

        def go(name: str, st: Station) -> None:
            outcomes[name] = st.run(run_index)
            if close_after:
                st.close()  # a simulated IMU costs CPU while it streams; the solver has the run by now

        threads = [threading.Thread(target=go, args=(n, s), name=f"station {n}") for n, s in self.stations.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return outcomes

    def close(self) -> None:
        self._stop.set()
        for name, cmds in self.commands.items():
            cmds.close()
            self.stations[name].agent.shutdown("the in-process line is closing")  # ends a run in progress
        for loop in self._loops:
            loop.join(timeout=30)
        self.solver.close()  # first, so stations leaving the bus are not reported as lost runs
        for st in self.stations.values():
            if not st.closed:
                st.close()
        if self.results is not None:
            self.results.close()
        for sub in self._subs:
            with suppress(zenoh.ZError):
                sub.undeclare()
        for s in self._sessions:
            with suppress(zenoh.ZError):
                s.close()
        self.router.close()
