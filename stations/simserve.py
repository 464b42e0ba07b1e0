"""Simulated hardware for a station in this process: its world built from a station file's [simulator], and
``linecal sim serve``, the fake Maestro and IMUs served on pseudo-terminals until stopped."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from shared.atomic import write_text_atomic
from shared.errors import ConfigError
from stations.config import StationConfig, with_state_dir
from stations.sim.pty_server import PtyServer
from stations.sim.world import SimWorld

log = logging.getLogger("linecal.sim")


def sim_world(cfg: StationConfig, keep_truth: bool = True) -> SimWorld:
    """The simulated gimbal and IMUs of a station file with a [simulator] (not registered yet)."""
    if cfg.simulator is None:
        raise ConfigError(f"station {cfg.station} has no [simulator] section: nothing to simulate")
    sim = cfg.simulator if keep_truth else cfg.simulator.model_copy(update={"truth_out": None})
    return SimWorld(cfg.station, sim, cfg.gimbal, {s.slot: s.adapter for s in cfg.slots})


def serve_sim(cfg: StationConfig, state_dir: Path, ports_out: Path | None, stop: threading.Event) -> dict[str, str]:
    """Serve the station's fake Maestro and IMUs on ptys until ``stop``; the pty of each (written to
    ``ports_out`` as JSON once they are up). The simulator's truth goes under ``state_dir``: the shipped station
    files sit in a folder that is not ours to write in."""
    world = sim_world(with_state_dir(cfg, state_dir))
    servers = {"maestro": PtyServer(world.maestro)}
    for s in cfg.slots:
        servers[f"imu{s.slot}"] = PtyServer(world.device(f"imu{s.slot}"))
    ports = {name: srv.path for name, srv in servers.items()}
    try:
        if ports_out is not None:
            write_text_atomic(ports_out, json.dumps(ports))
        log.info("simulated %s ready on %s", cfg.station, ports)
        stop.wait()
    finally:
        for srv in servers.values():
            srv.close()
    return ports
