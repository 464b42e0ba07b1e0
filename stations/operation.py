"""A station in operation (``linecal station``): built from its file, it runs batch after batch, each from the
command line, the operator's batch file or a start command on the bus, and waits for each run to be filed;
until the batches asked for are done, a stop signal comes, or a device stays down. Started again after a
kill, it first ends or takes up the runs it was stopped in (``stations.restart``): a verification taken up
again is its first batch."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from shared.signals import stop_on_signals
from stations.agent import new_run_id
from stations.batch_file import BatchFile
from stations.commands import BATCH_POLL_S, QueuedBatch, StationCommands
from stations.config import StationConfig
from stations.filing import wait_filed
from stations.restart import Restart
from stations.runner import Station, build_station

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


def _first_batch(station: Station, batches: Batches, watch: BatchFile | None,
                 stop: threading.Event) -> tuple[QueuedBatch | None, dict[int, str] | None, str]:
    """The first batch as far as it is known while the station starts: the command line's, a simulated
    station's own, or the batch file if it is in place already (read and removed, so it runs first); with
    the serials it names and where it came from."""
    sid = station.config.station
    if batches.serials is not None:
        return QueuedBatch(batches.serials, new_run_id(sid), "command line"), batches.serials, "--serial"
    if watch is None and not batches.commands:
        return QueuedBatch(None, new_run_id(sid), "simulator"), station.simulated_serials(0), "the simulator's units"
    if watch is not None:
        serials = watch.poll()
        if serials is None and watch.path.exists() and not stop.wait(BATCH_POLL_S):
            serials = watch.poll()  # read once it holds still, as every batch file
        if serials is not None:
            return QueuedBatch(serials, new_run_id(sid), watch.path.name), serials, f"the batch file {watch.path}"
    return None, None, ("its batches come from start commands on the bus" if watch is None else
                        f"the batch file {watch.path} was not there")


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
        first: QueuedBatch | None = None
        resumed: QueuedBatch | None = None
        restart = Restart(station)
        restart.end_routines()
        if restart.verifications:
            first, serials, source = _first_batch(station, batches, watch, stop)
            if (run := restart.settle(serials, source)) is not None:
                first = resumed = QueuedBatch(run.serials, run.run_id, "restart (its verification taken up again)")
        i = 0
        while (runs == 0 or i < runs) and not stop.is_set():
            if first is not None:  # known at start: the verification taken up again, or the batch it saw
                batch, first = first, None
                commands.claim(batch)
            elif waits:
                log.info("waiting for the next batch of units: %s", waits)
                waited = commands.next_batch(stop, watch)
                if waited is None:
                    break
                batch = waited
            else:
                batch = QueuedBatch(batches.serials, new_run_id(config.station), "command line")
                commands.claim(batch)  # start commands are refused here: nothing else can hold the station
            if stop.is_set():
                break
            outcome = commands.run(i, batch, resume=batch is resumed)
            if stop.is_set():
                break  # aborted on request or the agent gave up: not a failed batch
            failures += not (outcome.completed and wait_filed(station, outcome.run_id, report_timeout_s))
            i += 1
    finally:
        commands.close()
        station.close()
    lost = station.agent.lost_reason if station.agent.lost.is_set() else None
    return Operated(failures, stopped_by[0] if stopped_by else None, lost)
