"""What a station keeps of its runs until the solver's final report: every message, in publication order.

A solver that restarts, or one that takes over the runs of a solver that died, fetches a retained run from
the station (query ``station/<sid>/runs/<run id>``) and fits it without the routine running again. The
store is bounded by ``[retention]`` of the station file: past ``max_runs`` runs or ``max_bytes`` bytes the
oldest run is dropped, logged and announced (``station/<sid>/retention``), as nobody could fetch it again.

With ``[retention] dir`` the runs are kept on disk as well (``stations.retention_disk``), each message
written and fsynced before it is published, so a station started again holds what it held: it answers for
those runs as before, and finds the runs it was stopped in the middle of (``interrupted``), which it then
ends or takes up (``stations.restart``). A run's file goes with the run: released by its final report, or
dropped past a bound. A run whose file cannot be written (a full disk) is kept in memory only, said once.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import Field

from shared.frozen import Frozen
from shared.wire.results import RetainedRun, RetainedState
from stations.retention_disk import LoadedRun, RunFile, load_folder, station_folder
from stations.retention_format import MESSAGE_KINDS, RecordKind

log = logging.getLogger("linecal.station")

#: Which key a retained message was published on.
MessageKind = Literal["events", "samples"]


class RetentionConfig(Frozen):
    """How much of its runs a station keeps for re-delivery. A run of the report's routine with two IMUs
    at 256 Hz is about 2.3 MB; the defaults keep the latest four runs, so a solver may be down for
    about three cycles (plus the one in progress) before a run is lost."""

    max_runs: int = Field(default=4, ge=1)
    max_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    #: The folder the runs are kept in on disk (the station's in a folder of its own under it, named after the
    #: station), so that a station started again still holds them; None: in memory only, gone with the process.
    dir: Path | None = None


@dataclass
class _Kept:
    messages: list[tuple[MessageKind, bytes]] = field(default_factory=list)
    size: int = 0
    #: The station published the run's end: nothing more will come.
    complete: bool = False
    #: The routine is done and the verification phase follows (``RunCompleted`` with a ``[verify]``).
    verifying: bool = False
    #: The station gave the run up (it was started again during it): ``reason`` says why.
    abandoned: bool = False
    reason: str = ""
    #: The solver's ``fitted`` report (JSON), for a verification taken up after a restart.
    report: bytes | None = None
    file: RunFile | None = None
    #: Found on disk at start (the station ran it before it was started again).
    loaded: bool = False

    @property
    def state(self) -> RetainedState:
        return "abandoned" if self.abandoned else ("verifying" if self.verifying and not self.complete else "")


@dataclass(frozen=True)
class Interrupted:
    """A run found on disk at start that had not ended: its messages, whether its routine was done (the
    verification followed) and the solver's ``fitted`` report if it had come (JSON)."""

    run_id: str
    messages: list[tuple[MessageKind, bytes]]
    verifying: bool
    report: bytes | None


#: Run ids remembered after they were released or dropped, so a late message does not retain them again.
_FORGOTTEN_KEPT = 1024


def _record_kind(kind: MessageKind, ends_run: bool, verify_next: bool) -> RecordKind:
    if kind == "samples":
        return RecordKind.SAMPLES
    return RecordKind.EVENT_END if ends_run else RecordKind.EVENT_VERIFY_NEXT if verify_next else RecordKind.EVENT


def _kept_of(run: LoadedRun) -> _Kept:
    kept = _Kept(file=run.file, loaded=True)
    for kind, payload in run.records:
        if kind in MESSAGE_KINDS:
            kept.messages.append(("samples" if kind is RecordKind.SAMPLES else "events", payload))
            kept.size += len(payload)
            kept.complete = kept.complete or kind is RecordKind.EVENT_END
            kept.verifying = kept.verifying or kind is RecordKind.EVENT_VERIFY_NEXT
        elif kind is RecordKind.REPORT:
            kept.report = payload
        elif kind is RecordKind.NOTE:
            with suppress(ValueError, TypeError, AttributeError):  # a note it cannot read says nothing
                note = json.loads(payload)
                kept.abandoned = note.get("state") == "abandoned"
                kept.reason = str(note.get("reason", ""))
    return kept


class RunRetention:
    """Thread-safe: the agent's thread, the slot readers and Zenoh's threads all touch it. ``station`` names
    the station's own folder under ``config.dir``."""

    def __init__(self, config: RetentionConfig | None = None,
                 on_drop: Callable[[str, str, list[str]], None] | None = None, station: str = "station") -> None:
        self.config = config or RetentionConfig()
        #: Called (run id, reason, run ids still retained) after a run was dropped, outside the lock.
        self._on_drop = on_drop
        self.station = station
        self._runs: OrderedDict[str, _Kept] = OrderedDict()
        self._gone: OrderedDict[str, None] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.counters = {"runs_released": 0, "runs_dropped": 0}
        self.folder = station_folder(self.config.dir, station) if self.config.dir is not None else None
        self._order = 0
        if self.folder is not None:
            loaded = load_folder(self.folder, station)
            for run in loaded:
                kept = self._runs[run.header.run_id] = _kept_of(run)
                self._bytes += kept.size
                self._order = max(self._order, run.header.order + 1)
            if loaded:
                log.info("station %s holds %d run(s) from before it was started: %s", station, len(loaded),
                         ", ".join(f"{rid} ({self._said(k)})" for rid, k in self._runs.items()))
            with self._lock:
                dropped = self._bound()
            self._announce(dropped)

    @staticmethod
    def _said(kept: _Kept) -> str:
        if kept.abandoned:
            return f"given up: {kept.reason}"
        if kept.complete:
            return "ended, waiting for its final report"
        return "stopped after its routine, in its verification" if kept.verifying else "stopped during its routine"

    @property
    def size_bytes(self) -> int:
        with self._lock:
            return self._bytes

    def add(self, run_id: str, kind: MessageKind, payload: bytes, *, ends_run: bool = False,
            verify_next: bool = False) -> None:
        """Keep one published message of ``run_id`` (``ends_run``: the run's last, its end or abort;
        ``verify_next``: the routine's end, with the verification to follow)."""
        with self._lock:
            if run_id in self._gone:
                return
            kept = self._runs.get(run_id)
            if kept is None:
                kept = self._runs[run_id] = self._new(run_id)
            kept.messages.append((kind, payload))
            kept.size += len(payload)
            kept.complete = kept.complete or ends_run
            kept.verifying = kept.verifying or verify_next
            self._bytes += len(payload)
            self._write(run_id, kept, _record_kind(kind, ends_run, verify_next), payload)
            dropped = self._bound()
        self._announce(dropped)

    def _new(self, run_id: str) -> _Kept:
        kept = _Kept()
        if self.folder is not None:
            try:
                kept.file = RunFile.create(self.folder, self.station, run_id, self._order)
                self._order += 1
            except OSError as exc:
                log.error("run %s: the station's retention cannot make its file in %s (%s); the run is kept in "
                          "memory only and is lost if the station stops before its final report", run_id,
                          self.folder, exc.strerror or exc)
        return kept

    def _write(self, run_id: str, kept: _Kept, kind: RecordKind, payload: bytes) -> None:
        """Append one record to the run's file (under the lock); a file that cannot take it goes whole, so that
        what is on disk is never a run with a hole."""
        if kept.file is None:
            return
        try:
            kept.file.append(kind, payload)
        except OSError as exc:
            log.error("run %s: the station's retention cannot write to %s (%s); the run is kept in memory only "
                      "from now and is lost if the station stops before its final report; free space there",
                      run_id, kept.file.path, exc.strerror or exc)
            with suppress(OSError):
                kept.file.remove()
            kept.file = None

    def _bound(self) -> list[tuple[str, str]]:
        """Drop the oldest runs past the bounds (under the lock); the runs dropped, with the reason."""
        cfg = self.config
        dropped: list[tuple[str, str]] = []
        while len(self._runs) > cfg.max_runs:
            dropped.append(self._drop_oldest(f"more than max_runs = {cfg.max_runs} runs await their final report"))
        while self._bytes > cfg.max_bytes and self._runs:
            dropped.append(self._drop_oldest(f"the retained runs exceed max_bytes = {cfg.max_bytes} bytes"))
        return dropped

    def _announce(self, dropped: list[tuple[str, str]]) -> None:
        if not dropped:
            return
        retained = self.run_ids()
        for rid, reason in dropped:
            log.warning("run %s dropped from the station's retention (%s): if no solver has filed it, it cannot be "
                        "fetched again and its units must be run again; raise [retention] max_runs or max_bytes "
                        "or check the solver", rid, reason)
            if self._on_drop is not None:
                self._on_drop(rid, reason, retained)

    def _drop_oldest(self, reason: str) -> tuple[str, str]:
        rid, kept = self._runs.popitem(last=False)
        self._discard(rid, kept)
        self.counters["runs_dropped"] += 1
        return rid, reason

    def _discard(self, run_id: str, kept: _Kept) -> None:
        self._bytes -= kept.size
        if kept.file is not None:
            try:
                kept.file.remove()
            except OSError as exc:  # it stays on disk: the next start finds it again, which does no harm
                log.error("run %s: could not remove its retained file %s: %s", run_id, kept.file.path, exc)
        self._gone[run_id] = None
        while len(self._gone) > _FORGOTTEN_KEPT:
            self._gone.popitem(last=False)

    def release(self, run_id: str) -> bool:
        """The run's final report came: it is not needed any more. True if it was retained."""
        with self._lock:
            kept = self._runs.pop(run_id, None)
            if kept is None:
                return False
            self._discard(run_id, kept)
            self.counters["runs_released"] += 1
        log.info("run %s released from retention (its final report came)", run_id)
        return True

    def note_report(self, run_id: str, payload: bytes) -> None:
        """The solver's ``fitted`` report on a run whose verification follows: kept with the run, so that the
        verification can be taken up after a restart without the solver sending it again."""
        with self._lock:
            kept = self._runs.get(run_id)
            if kept is None or not kept.verifying or kept.complete or kept.report is not None:
                return
            kept.report = payload
            self._write(run_id, kept, RecordKind.REPORT, payload)

    def abandon(self, run_id: str, reason: str) -> None:
        """The station gives the run up (it was started again during it): said in its listing from now on."""
        with self._lock:
            kept = self._runs.get(run_id)
            if kept is None:
                return
            kept.abandoned, kept.reason = True, reason
            self._write(run_id, kept, RecordKind.NOTE, json.dumps({"state": "abandoned", "reason": reason}).encode())

    def interrupted(self) -> list[Interrupted]:
        """The runs found on disk at start that had not ended and were not given up, oldest first."""
        with self._lock:
            return [Interrupted(rid, list(k.messages), k.verifying, k.report) for rid, k in self._runs.items()
                    if k.loaded and not k.complete and not k.abandoned]

    def report(self, run_id: str) -> bytes | None:
        """The solver's ``fitted`` report kept with the run (JSON), or None."""
        with self._lock:
            kept = self._runs.get(run_id)
            return kept.report if kept is not None else None

    def run_ids(self) -> list[str]:
        with self._lock:
            return list(self._runs)

    def listing(self) -> list[RetainedRun]:
        """The retained runs, oldest first."""
        with self._lock:
            return [RetainedRun(run_id=rid, complete=k.complete, messages=len(k.messages), size_bytes=k.size,
                                state=k.state, reason=k.reason if k.abandoned else "")
                    for rid, k in self._runs.items()]

    def messages(self, run_id: str) -> list[tuple[MessageKind, bytes]] | None:
        """A snapshot of the run's messages in publication order, or None if it is not retained."""
        with self._lock:
            kept = self._runs.get(run_id)
            return None if kept is None else list(kept.messages)

    def close(self) -> None:
        """Close the runs' files; they stay on disk for the next start, and a message kept after this (a
        reader's last block) is kept in memory only."""
        with self._lock:
            self.folder = None
            for kept in self._runs.values():
                if kept.file is not None:
                    kept.file.close()
                    kept.file = None
