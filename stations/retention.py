"""What a station keeps of its runs until the solver's final report: every message, in publication order.

A solver that restarts, or one that takes over the runs of a solver that died, fetches a retained run from
the station (query ``station/<sid>/runs/<run id>``) and fits it without the routine running again. The
store is bounded by ``[retention]`` of the station file: past ``max_runs`` runs or ``max_bytes`` bytes the
oldest run is dropped, logged and announced (``station/<sid>/retention``), as nobody could fetch it again.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from pydantic import Field

from shared.frozen import Frozen
from shared.wire.results import RetainedRun

log = logging.getLogger("linecal.station")

#: Which key a retained message was published on.
MessageKind = Literal["events", "samples"]


class RetentionConfig(Frozen):
    """How much of its runs a station keeps for re-delivery. A run of the report's routine with two IMUs
    at 256 Hz is about 2.3 MB; the defaults keep the latest four runs, so a solver may be down for
    about three cycles (plus the one in progress) before a run is lost."""

    max_runs: int = Field(default=4, ge=1)
    max_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)


@dataclass
class _Kept:
    messages: list[tuple[MessageKind, bytes]] = field(default_factory=list)
    size: int = 0
    complete: bool = False


#: Run ids remembered after they were released or dropped, so a late message does not retain them again.
_FORGOTTEN_KEPT = 1024


class RunRetention:
    """Thread-safe: the agent's thread, the slot readers and Zenoh's threads all touch it."""

    def __init__(self, config: RetentionConfig | None = None,
                 on_drop: Callable[[str, str, list[str]], None] | None = None) -> None:
        self.config = config or RetentionConfig()
        #: Called (run id, reason, run ids still retained) after a run was dropped, outside the lock.
        self._on_drop = on_drop
        self._runs: OrderedDict[str, _Kept] = OrderedDict()
        self._gone: OrderedDict[str, None] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.counters = {"runs_released": 0, "runs_dropped": 0}

    @property
    def size_bytes(self) -> int:
        with self._lock:
            return self._bytes

    def add(self, run_id: str, kind: MessageKind, payload: bytes, *, ends_run: bool = False) -> None:
        """Keep one published message of ``run_id`` (``ends_run``: the run's last, its end or abort)."""
        dropped: list[tuple[str, str]] = []
        with self._lock:
            if run_id in self._gone:
                return
            kept = self._runs.get(run_id)
            if kept is None:
                kept = self._runs[run_id] = _Kept()
            kept.messages.append((kind, payload))
            kept.size += len(payload)
            kept.complete = kept.complete or ends_run
            self._bytes += len(payload)
            cfg = self.config
            while len(self._runs) > cfg.max_runs:
                dropped.append(self._drop_oldest(f"more than max_runs = {cfg.max_runs} runs await their final "
                                                 "report"))
            while self._bytes > cfg.max_bytes and self._runs:
                dropped.append(self._drop_oldest(f"the retained runs exceed max_bytes = {cfg.max_bytes} bytes"))
            retained = list(self._runs)
        for rid, reason in dropped:
            log.warning("run %s dropped from the station's retention (%s): if no solver has filed it, it cannot be "
                        "fetched again and its units must be run again; raise [retention] max_runs or max_bytes "
                        "or check the solver", rid, reason)
            if self._on_drop is not None:
                self._on_drop(rid, reason, retained)

    def _drop_oldest(self, reason: str) -> tuple[str, str]:
        rid, kept = self._runs.popitem(last=False)
        self._bytes -= kept.size
        self._forget(rid)
        self.counters["runs_dropped"] += 1
        return rid, reason

    def _forget(self, run_id: str) -> None:
        self._gone[run_id] = None
        while len(self._gone) > _FORGOTTEN_KEPT:
            self._gone.popitem(last=False)

    def release(self, run_id: str) -> bool:
        """The run's final report came: it is not needed any more. True if it was retained."""
        with self._lock:
            kept = self._runs.pop(run_id, None)
            if kept is None:
                return False
            self._bytes -= kept.size
            self._forget(run_id)
            self.counters["runs_released"] += 1
        log.info("run %s released from retention (its final report came)", run_id)
        return True

    def listing(self) -> list[RetainedRun]:
        """The retained runs, oldest first."""
        with self._lock:
            return [RetainedRun(run_id=rid, complete=k.complete, messages=len(k.messages), size_bytes=k.size)
                    for rid, k in self._runs.items()]

    def messages(self, run_id: str) -> list[tuple[MessageKind, bytes]] | None:
        """A snapshot of the run's messages in publication order, or None if it is not retained."""
        with self._lock:
            kept = self._runs.get(run_id)
            return None if kept is None else list(kept.messages)
