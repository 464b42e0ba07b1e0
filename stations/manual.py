"""A gimbal for manual control (``linecal gimbal``): its Maestro driver probed, and the simulated world behind
it when the station file simulates one."""

from __future__ import annotations

import logging
from pathlib import Path

from shared.errors import ConfigError
from stations.clock import Clock, ScaledClock
from stations.config import load_station
from stations.gimbal import Gimbal, GimbalConfig
from stations.maestro.driver import MaestroDriver
from stations.sim.world import SimWorld
from stations.simserve import sim_world

log = logging.getLogger("linecal.station")


def open_gimbal(port: str | None, config: Path | None, device: int | None) -> tuple[Gimbal, SimWorld | None]:
    """The gimbal to command, and the simulated world behind it (or None). ``port`` and ``device`` override the
    station file's."""
    gimbal_cfg = GimbalConfig()
    timeout_s, baudrate = 0.2, 115200
    clock: Clock = ScaledClock(1.0)
    world = None
    given_port = port
    if config is not None:
        cfg = load_station(config)
        gimbal_cfg = cfg.gimbal
        port = port or cfg.maestro.port
        device = device if device is not None else cfg.maestro.device
        timeout_s, baudrate = cfg.maestro.timeout_s, cfg.maestro.baudrate
        if given_port is None and cfg.simulator is not None and port.startswith("linecalsim://"):
            # the simulated gimbal lives in this process: it starts at home each time. For one that keeps
            # its place between commands: `linecal sim serve --config ...` and --port its Maestro pty.
            world = sim_world(cfg, keep_truth=False).register()
            clock = world.clock
            log.info("simulated gimbal of %s in this process (it starts at home; `linecal sim serve` keeps one "
                     "running)", cfg.station)
    if port is None:
        raise ConfigError("no Maestro port: pass --port (e.g. /dev/ttyACM0) or --config STATION.toml")
    try:
        driver = MaestroDriver(port, device=device, timeout_s=timeout_s, baudrate=baudrate)
        try:
            driver.probe()  # before anything moves: is this a Maestro at all?
        except BaseException:
            driver.close()
            raise
    except BaseException:
        if world is not None:
            world.unregister()
        raise
    return Gimbal(gimbal_cfg, driver, clock), world
