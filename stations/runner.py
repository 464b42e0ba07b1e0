"""Assemble a station from its configuration: bus session, simulated hardware if configured, drivers,
agent. The same code serves ``linecal station``, the demo and the tests."""

from __future__ import annotations

import logging
from contextlib import suppress
from dataclasses import dataclass, field

import zenoh

from shared.bus import open_session, watch_bus
from shared.errors import LinecalError
from stations.agent import RunOutcome, StationAgent
from stations.clock import Clock, ScaledClock, VirtualClock
from stations.config import SlotConfig, StationConfig
from stations.imu.base import ImuSource
from stations.imu.config import open_imu
from stations.link import StationLink
from stations.maestro.driver import MaestroDriver
from stations.sim.world import SimWorld

log = logging.getLogger("linecal.station")


def open_slot_imu(slot: SlotConfig) -> ImuSource:
    """The IMU of a slot, opened from its configuration (at start-up and when it is opened again)."""
    return open_imu(slot.port, slot.adapter)


def open_maestro(config: StationConfig) -> MaestroDriver:
    """The station's Maestro, opened from its configuration (at start-up and when it is opened again)."""
    m = config.maestro
    return MaestroDriver(m.port, device=m.device, baudrate=m.baudrate, timeout_s=m.timeout_s)


@dataclass
class Station:
    config: StationConfig
    agent: StationAgent
    session: zenoh.Session
    world: SimWorld | None
    clock: Clock
    owns_session: bool = True
    closed: bool = False
    bus_watch: object = None
    #: The unit serial in each slot during the latest run.
    serials: dict[int, str] = field(default_factory=dict)

    def run(self, run_index: int, serials: dict[int, str] | None = None, run_id: str | None = None) -> RunOutcome:
        """Run batch number ``run_index`` (from 0) for ``serials`` (slot -> serial; a simulated station makes
        its own when None), as run ``run_id`` (a new id when None)."""
        if self.world is not None and run_index > 0:
            self.world.new_units(run_index)  # the next batch of simulated units is in the slots
        if serials is None:
            serials = self.simulated_serials(run_index)
            if serials is None:
                raise LinecalError("no unit serials given; pass one per slot (--serial SLOT=SERIAL)")
        self.serials = dict(serials)
        return self.agent.run(serials, run_id)

    def simulated_serials(self, run_index: int) -> dict[int, str] | None:
        """The serials of a simulated station's batch number ``run_index`` (None without a simulator)."""
        if self.world is None:
            return None
        return {s.slot: f"SIM-{self.config.station}-{run_index:03d}-{s.slot}" for s in self.config.slots}

    def resume(self, serials: dict[int, str], run_id: str) -> RunOutcome:
        """Take up the verification of run ``run_id``, stopped by a restart, for its units ``serials``."""
        self.serials = dict(serials)
        return self.agent.resume_verification(serials, run_id)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.agent.close()
        finally:  # whatever the agent's close ran into, the simulated devices and the session go
            if self.world is not None:
                self.world.unregister()
            if self.owns_session:
                with suppress(zenoh.ZError):
                    self.session.close()


def build_station(config: StationConfig, session: zenoh.Session | None = None) -> Station:
    world = None
    clock: Clock = ScaledClock(1.0)
    if config.simulator is not None:
        # simulated time is the agent's: it advances only in the agent's sleeps, whatever the load
        clock = VirtualClock(config.simulator.time_scale)
        world = SimWorld(config.station, config.simulator, config.gimbal,
                         {s.slot: s.adapter for s in config.slots}, clock).register()
    own = session is None
    watch = None
    try:
        if session is None:
            log.info("station %s: connecting to the bus %s", config.station, config.bus.connect or config.bus.listen)
            session = open_session(config.bus)
            watch = watch_bus(session, f"station {config.station}")
        servos = open_maestro(config)
        imus = {s.slot: open_slot_imu(s) for s in config.slots}
        link = StationLink(session, config.line, config.station, config.retention)
        agent = StationAgent(config, servos, imus, link, clock, reopen_imu=open_slot_imu,
                             reopen_servos=open_maestro)
    except BaseException:
        if world is not None:
            world.unregister()
        if own and session is not None:
            session.close()
        raise
    log.info("station %s ready: %d slot(s), routine %s", config.station, len(config.slots), agent.routine.name)
    station = Station(config, agent, session, world, clock, own)
    if own:
        station.bus_watch = watch
    return station
