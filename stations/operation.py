"""A station in operation (``linecal station``): built from its file, it runs batch after batch, each from the
command line, the operator's batch file or a start command on the bus, and waits for each run to be filed;
until the batches asked for are done, a stop signal comes, or a device stays down."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from shared.signals import stop_on_signals
from stations.agent import new_run_id
from stations.batch_file import BatchFile
from stations.commands import QueuedBatch, StationCommands
from stations.config import StationConfig
from stations.filing import wait_filed
from stations.runner import build_station

log = logging.getLogger("linecal.station")


@dataclass(frozen=True)
class Batches:
    """Where the batches come from: the same ``serials`` every run (the command line, or None: a simulated
    station makes its own), else the batch file ``serials_file`` and, with ``commands``, start commands."""

    serials: dict[int, str] | None = None
    serials_file: Path | None = None
    commands: bool = False


@dataclass(frozen=True)
class Operated:
    """How the operation ended: batches that failed (or whose units were not all filed), the signal that
    stopped it, and why a device was given up."""

    failures: int
    stopped_by: str | None
    lost_reason: str | None


def operate(config: StationConfig, batches: Batches, runs: int, report_timeout_s: float) -> Operated:
    """Run ``runs`` batches (0: until stopped), each waited on for ``report_timeout_s`` until filed."""
    station = build_station(config)
    try:
        # always declared: abort, home and jog work on every station; start only with --commands
        commands = StationCommands(station, accept_start=batches.commands, not_started=(
            f"station {config.station} does not take start commands: it was started without --commands (its "
            f"batches come from {'--serials-file' if batches.serials_file else '--serial or the simulator'})"))
    except BaseException:
        station.close()
        raise
    failures = 0
    stopped_by: list[str] = []

    def on_signal(name: str) -> None:  # systemd stop or Ctrl-C: end cleanly, reason on the bus
        stopped_by.append(name)
        commands.interrupt()
        station.agent.shutdown(f"the station was stopped ({name})")

    def on_lost() -> None:  # a device stayed down: end the batch wait too
        stop.set()
        commands.interrupt()

    stop = stop_on_signals(on_signal)
    station.agent.on_lost = on_lost
    slots = [s.slot for s in config.slots]
    watch = BatchFile(batches.serials_file, slots) if batches.serials_file else None
    waits = " or ".join(([f"{batches.serials_file} (lines SLOT=SERIAL)"] if watch else [])
                        + ([f"a start command on {commands.key}"] if batches.commands else []))
    try:
        i = 0
        while (runs == 0 or i < runs) and not stop.is_set():
            if waits:
                log.info("waiting for the next batch of units: %s", waits)
                batch = commands.next_batch(stop, watch)
                if batch is None:
                    break
            else:
                batch = QueuedBatch(batches.serials, new_run_id(config.station), "command line")
                commands.claim(batch)  # start commands are refused here: nothing else can hold the station
            if stop.is_set():
                break
            outcome = commands.run(i, batch)
            if stop.is_set():
                break  # aborted on request or the agent gave up: not a failed batch
            failures += not (outcome.completed and wait_filed(station, outcome.run_id, report_timeout_s))
            i += 1
    finally:
        commands.close()
        station.close()
    lost = station.agent.lost_reason if station.agent.lost.is_set() else None
    return Operated(failures, stopped_by[0] if stopped_by else None, lost)
