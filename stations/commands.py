"""The station's side of the bus commands (``shared.wire.commands``): start, abort, home, jog.

``StationCommands`` declares the station's ``command`` queryable and answers every query at once: the
Zenoh callback only validates, puts the work on a queue and replies; it never moves the gimbal itself
and never raises. The station's run loop takes its batches from ``next_batch`` (start commands, and the
operator's batch file if there is one, whichever comes first) and runs each with ``run``, which keeps the
"a batch is running" state the commands are judged against. Jog and Go Home are done by a worker thread
of their own, only while no batch is running; a run waits for a manual move in progress to finish.
"""

from __future__ import annotations

import logging
import queue
import threading
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import zenoh

from shared.batch import start_serials
from shared.errors import DataError, LinecalError
from shared.logtext import LOGGED_REASON, printable
from shared.wire.commands import (
    AbortCommand,
    CommandReply,
    HomeCommand,
    JogCommand,
    StartCommand,
    parse_command,
)
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON, Pose
from stations.agent import RunOutcome, new_run_id
from stations.gimbal import AngleOutOfRangeError
from stations.runner import Station

log = logging.getLogger("linecal.station")

#: How often the batch wait looks at the batch file (seconds); a command or a stop ends the wait at once.
BATCH_POLL_S = 0.5
#: Manual moves (jog, Go Home) accepted and not yet done, at most; one more is refused as busy.
MANUAL_QUEUE = 4


class BatchFileLike(Protocol):
    """What ``next_batch`` needs of the operator's batch file (``stations.batch_file.BatchFile``)."""

    path: Path

    def poll(self) -> dict[int, str] | None: ...


@dataclass(frozen=True)
class QueuedBatch:
    """A batch accepted for a run: serial per slot (None: a simulated station makes its own), the run's id,
    and where it came from (for the log)."""

    serials: dict[int, str] | None
    run_id: str
    source: str


class StationCommands:
    """Answers the station's command queryable and hands accepted batches to the run loop.

    ``accept_start``: whether start commands are taken (``linecal station --commands``, the in-process
    line's serve mode); without it a start is refused saying where the station takes its batches from,
    while abort, home and jog still work."""

    def __init__(self, station: Station, *, accept_start: bool = True, not_started: str = "") -> None:
        self.station = station
        self.agent = station.agent
        self.sid = station.config.station
        self.slots = sorted(s.slot for s in station.config.slots)
        self.accept_start = accept_start
        self._not_started = not_started or (
            f"station {self.sid} does not take start commands: it runs the batches given on its command line; "
            "start it with --commands to take them from the bus")
        self._lock = threading.Lock()
        #: The batch accepted or running (its run id), None while idle.
        self._current: str | None = None
        #: A batch read from the batch file while a start command's batch was accepted: it runs next.
        self._held: QueuedBatch | None = None
        self._batches: queue.Queue[QueuedBatch] = queue.Queue()
        #: Set when a batch is queued or the wait is interrupted: ends ``next_batch``'s wait at once.
        self._wake = threading.Event()
        self._interrupted = False
        self._manual: queue.Queue[tuple[str, Pose | None] | None] = queue.Queue()
        self._manual_pending = 0  # accepted and not yet done (under ``_lock``)
        self._closing = threading.Event()
        #: Every finished run, in order (for a watcher: the in-process line's tests, a console's demo).
        self.outcomes: queue.Queue[RunOutcome] = queue.Queue()
        self.key = LineKeys(station.config.line).station_command(self.sid)
        self._worker = threading.Thread(target=self._manual_moves, name=f"manual moves {self.sid}", daemon=True)
        self._worker.start()
        try:
            self._queryable = station.session.declare_queryable(self.key, self._on_query)
        except zenoh.ZError as exc:
            self._closing.set()
            self._manual.put(None)
            raise LinecalError(f"station {self.sid}: cannot declare its command queryable {self.key}: {exc}") from exc
        self.agent.publish_idle()  # a viewer sees the station there and idle before any run

    # -- the queryable -------------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else None
        try:
            reply = self.handle(payload)
        except Exception as exc:  # a Zenoh callback must not raise: the querier gets the reason instead
            log.exception("station %s: command failed", self.sid)
            reply = CommandReply(accepted=False, reason=f"station {self.sid} failed to handle the command: {exc}")
        with suppress(zenoh.ZError):  # the querier may be gone
            query.reply(self.key, reply.model_dump_json().encode(), encoding=zenoh.Encoding(ENCODING_JSON))

    def handle(self, payload: bytes | None) -> CommandReply:
        """The reply to one command payload (JSON); the work it asks for is queued, never done here."""
        cmd = parse_command(payload)
        if isinstance(cmd, str):
            reply = CommandReply(accepted=False, reason=cmd)
        elif self._closing.is_set():
            reply = CommandReply(accepted=False, reason=f"station {self.sid} is stopping; it takes no commands")
        elif isinstance(cmd, StartCommand):
            reply = self._start(cmd)
        elif isinstance(cmd, AbortCommand):
            reply = self._abort(cmd)
        else:
            reply = self._manual_move(cmd)
        what = "(not a command)" if isinstance(cmd, str) else cmd.command
        sender = "" if isinstance(cmd, str) else cmd.sender()  # the user name's rule keeps it on one line
        if reply.accepted:
            log.info("station %s: command %s%s accepted%s", self.sid, what, sender,
                     f" (run {reply.run_id})" if reply.run_id else "")
        else:
            log.warning("station %s: command %s%s refused: %s", self.sid, what, sender,
                        printable(reply.reason, LOGGED_REASON))
        return reply

    def _busy(self) -> str | None:
        return self._current or self.agent.run_id

    def _devices_down(self, slots: list[int]) -> str:
        """Why the devices a batch on ``slots`` needs are not all working ("" when they are)."""
        if self.agent.lost.is_set():
            return self.agent.lost_reason
        down = [r.error for s, r in self.agent.readers.items() if s in slots and r.error is not None]
        if self.agent.maestro_down is not None:
            down.insert(0, f"Maestro: {self.agent.maestro_down}")
        return "; ".join(down)

    def _start(self, cmd: StartCommand) -> CommandReply:
        if not self.accept_start:
            return CommandReply(accepted=False, reason=self._not_started)
        try:
            serials = start_serials(cmd.serials, self.slots, self.sid)
        except DataError as exc:
            return CommandReply(accepted=False, reason=str(exc))
        with self._lock:
            if (busy := self._busy()) is not None:
                return CommandReply(accepted=False, reason=(
                    f"station {self.sid} is running batch {busy}; start the next one when it has ended, or abort "
                    "it first"))
            if down := self._devices_down(sorted(serials)):
                return CommandReply(accepted=False, reason=(
                    f"station {self.sid} is degraded ({down}); a batch can start once its devices work again"))
            run_id = new_run_id(self.sid)
            self._current = run_id
            self._drain_manual()  # a jog still waiting would only be refused once the run holds the gimbal
            self._batches.put(QueuedBatch(serials, run_id, "start command"))
            self._wake.set()
        return CommandReply(accepted=True, run_id=run_id)

    def _abort(self, cmd: AbortCommand) -> CommandReply:
        with self._lock:
            run_id = self._busy()
            if run_id is None:
                return CommandReply(accepted=False, reason=f"no batch is running on station {self.sid}: nothing to "
                                                           "abort")
            # also a batch accepted but not begun: it then aborts as it begins
            self.agent.abort(f"aborted by command{cmd.sender()}: {cmd.reason}", run_id)
        return CommandReply(accepted=True, run_id=run_id)

    def _manual_move(self, cmd: HomeCommand | JogCommand) -> CommandReply:
        pose = cmd.pose() if isinstance(cmd, JogCommand) else None
        what = "jog" if pose is not None else "Go Home"
        if pose is not None:
            try:
                self.agent.config.gimbal.targets(pose)  # every angle against its axis range, before anything moves
            except AngleOutOfRangeError as exc:
                return CommandReply(accepted=False, reason=f"jog refused: {exc}")
        with self._lock:
            if (busy := self._busy()) is not None:
                return CommandReply(accepted=False, reason=(
                    f"station {self.sid} is running batch {busy}; {what} only when it is idle (abort the batch "
                    "first)"))
            if self.agent.maestro_down is not None:
                return CommandReply(accepted=False, reason=(
                    f"the Maestro of station {self.sid} is down ({self.agent.maestro_down}); {what} once it is "
                    "back"))
            if self._manual_pending >= MANUAL_QUEUE:
                return CommandReply(accepted=False, reason=(
                    f"station {self.sid} has {MANUAL_QUEUE} moves not yet done; send the next one when the gimbal "
                    "has stopped"))
            self._manual_pending += 1
            self._manual.put((what, pose))
        return CommandReply(accepted=True)

    def _drain_manual(self) -> None:
        """Drop the manual moves not begun (under ``_lock``)."""
        with suppress(queue.Empty):
            while True:
                item = self._manual.get_nowait()
                if item is None:  # closing: keep the worker's stop
                    self._manual.put(None)
                    return
                self._manual_pending -= 1

    def _manual_moves(self) -> None:
        while True:
            item = self._manual.get()
            if item is None or self._closing.is_set():
                return
            what, pose = item
            try:
                arrived = self.agent.manual_move(pose)
            except Exception as exc:  # the thread must live on: the next jog may work
                if self._closing.is_set():
                    return
                log.warning("station %s: %s not done: %s", self.sid, what, exc)
            else:
                log.info("station %s: %s done: pan %.2f, roll %.2f, tilt %.2f deg", self.sid, what,
                         arrived.pan_deg, arrived.roll_deg, arrived.tilt_deg)
            finally:
                with self._lock:
                    self._manual_pending -= 1

    # -- the run loop's side ---------------------------------------------------------------------------
    def claim(self, batch: QueuedBatch) -> bool:
        """Take ``batch`` (not from a start command) as the running one; False if a start command's batch was
        accepted first (that one runs first)."""
        with self._lock:
            if self._busy() is not None:
                return False
            self._current = batch.run_id
            return True

    def next_batch(self, stop: threading.Event, batch_file: BatchFileLike | None = None) -> QueuedBatch | None:
        """Wait for the next batch: an accepted start command, or the operator's batch file (``poll()`` is
        looked at every ``BATCH_POLL_S``), whichever comes first. None once ``stop`` is set or ``interrupt``
        was called."""
        while not (stop.is_set() or self._closing.is_set() or self._interrupted):
            self._wake.clear()  # before looking: a batch queued from now on wakes the wait below
            with suppress(queue.Empty):
                return self._batches.get_nowait()
            if self._held is not None and self.claim(self._held):
                held, self._held = self._held, None
                return held
            if self._held is None and batch_file is not None:
                serials = batch_file.poll()
                if serials is not None:
                    batch = QueuedBatch(serials, new_run_id(self.sid), str(batch_file.path.name))
                    if self.claim(batch):
                        return batch
                    self._held = batch  # a start command came first: this batch runs after it
            self._wake.wait(BATCH_POLL_S)  # the batch file is polled; a start command or a stop ends it at once
        return None

    def interrupt(self) -> None:
        """End a ``next_batch`` wait at once, and every later one (a stop signal; safe in a signal handler as
        far as setting an event is)."""
        self._interrupted = True
        self._wake.set()

    def run(self, index: int, batch: QueuedBatch, resume: bool = False) -> RunOutcome:
        """Run ``batch`` as batch number ``index`` of the station (``resume``: take up the verification of its
        run, which a restart stopped); the station is idle again afterwards."""
        log.info("station %s: batch %s from the %s", self.sid, batch.run_id, batch.source)
        try:
            if resume and batch.serials is not None:
                outcome = self.station.resume(batch.serials, batch.run_id)
            else:
                outcome = self.station.run(index, batch.serials, batch.run_id)
        finally:
            with self._lock:
                if self._current == batch.run_id:
                    self._current = None
        self.outcomes.put(outcome)
        return outcome

    def serve(self, stop: threading.Event, runs: int = 0) -> None:
        """Run every batch that comes (``runs`` of them, 0: until ``stop``); for a station that only takes
        start commands (the in-process line's serve mode)."""
        i = 0
        while (runs == 0 or i < runs) and not stop.is_set():
            batch = self.next_batch(stop)
            if batch is None:
                return
            self.run(i, batch)
            i += 1

    def close(self) -> None:
        self._closing.set()
        self.interrupt()
        self._manual.put(None)
        with suppress(zenoh.ZError):
            self._queryable.undeclare()
        # a manual move in progress ends when the agent closes (its stop ends the move's waits)
