"""How a solver runs: its line, its worker id, its bus, how it fits, batches, waits and retries."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.metrics.config import MetricsConfig
from services.solver.fitting import FitSettings
from shared.bus import BusConfig
from shared.frozen import Frozen


class SolverConfig(Frozen):
    line: str = "line"
    worker: str = "solver-1"
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    fit: FitSettings = FitSettings()
    #: A batch closes when this many units are waiting, or this long after its first unit arrived. By default
    #: a batch takes what is waiting and does not wait for more: every station waits, gimbal still, for its
    #: fit, and the runs that end during a batch's fit make the next batch.
    batch_units: int = Field(default=64, ge=1)
    batch_window_s: float = Field(default=0.0, ge=0)
    #: How long a completed run waits for sample blocks and segments still on their way before its station
    #: is asked for what it lacks (and how long between two asks).
    grace_s: float = Field(default=5.0, gt=0)
    #: How long a station may take to send the blocks and segments a run lacks once asked; then the run
    #: fails naming them.
    repair_timeout_s: float = Field(default=60.0, gt=0)
    #: A station that leaves the bus keeps its runs this long: back within it (a router restart, a network
    #: hiccup), they go on and what they missed is fetched from its retention; still gone, they are failed.
    rejoin_grace_s: float = Field(default=30.0, gt=0)
    #: A run that receives nothing for this long while its station stays on the bus is failed (hung).
    idle_timeout_s: float = Field(default=600.0, gt=0)
    #: Sample blocks of runs whose start has not come are held up to this many bytes in all (decoded: 44
    #: bytes a sample); past it the oldest such run's blocks are dropped, logged.
    unstarted_max_bytes: int = Field(default=64 * 1024 * 1024, ge=0)
    #: Directory where records wait for the results service's acknowledgement (survives a restart).
    spool: Path | None = None
    #: Build the solvers for this many poses at start-up (the routine's static pose count).
    warm_poses: int = 45
    #: The line's default product (a product TOML file) for runs whose station names none; without it such
    #: runs are UNRATED, never PASS.
    product_file: Path | None = None
    #: How often the stations are asked for the runs they retain (besides at start and when a solver
    #: leaves): a run nobody filed is fetched, a final report a station missed is sent again.
    adopt_interval_s: float = Field(default=30.0, gt=0)
    #: How long a station may take to list its runs or replay one.
    fetch_timeout_s: float = Field(default=30.0, gt=0)
    #: A run with a verification phase: how long (real time after its ``fitted`` report) the station may
    #: take to send its ``RunVerified``; then its units are filed with a failed ``verification`` check.
    verify_timeout_s: float = Field(default=600.0, gt=0)
    #: The line's record signing key (``record-signing.key`` from ``linecal deploy certs``, mode 0600): every
    #: record is signed with it (``shared.signing``). Without it records are filed unsigned, saying so
    #: (``"signature": null``), and ``linecal results verify`` fails them unless given ``--allow-unsigned``.
    signing_key_file: Path | None = None
    #: The solver's Prometheus metrics and health endpoints (off unless the file turns them on).
    metrics: MetricsConfig = MetricsConfig()
