"""Asking the stations for what they retain (``stations.retention``): every station's listing of its runs,
and one run's messages in the station's order. Every answer is checked before it is used: a station that
answers badly costs the solver that one answer (counted and logged, the run fetched again later), never the
sweep it is part of."""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass

import zenoh
from pydantic import ValidationError

from shared.logtext import printable
from shared.wire.keys import LineKeys
from shared.wire.results import RetainedRun, RetainedRuns, RunSelection, RunsInProgress

log = logging.getLogger("linecal.solver")

#: A retained message: the key it was published on (``events`` or ``samples``) and its payload.
Message = tuple[str, bytes]


@dataclass(frozen=True)
class StationListing:
    """A station's retained runs, and which of them it still makes (None: a station that does not say)."""

    station: str
    runs: list[RetainedRun]
    running: frozenset[str] | None = None

    def still_made(self, run_id: str) -> bool | None:
        """Whether the station goes on with the run; None if it does not say."""
        return None if self.running is None else run_id in self.running


@dataclass(frozen=True)
class Fetched:
    """A run's messages as the station replayed them, in its order; or, with ``messages`` None, why not."""

    messages: list[Message] | None
    reason: str = ""
    #: The station answered (it said it retains no such run, or answered out of place); False: no answer.
    answered: bool = False


def _place(attachment: zenoh.ZBytes | None) -> tuple[int, int, str, int] | None:
    """A replayed message's place in its run from its attachment: its index, the run's message count, its
    key and how many messages the answer holds (a part of the run, or all of it from a station that does
    not say); None if it has no place."""
    if attachment is None:
        return None
    try:
        meta = json.loads(attachment.to_bytes())
    except ValueError:
        return None
    if not isinstance(meta, dict):
        return None
    i, n, kind, sent = meta.get("i"), meta.get("n"), meta.get("kind"), meta.get("sent", meta.get("n"))
    if isinstance(i, int) and isinstance(n, int) and isinstance(sent, int) and 0 <= i < n and 0 < sent <= n \
            and kind in ("events", "samples"):
        return i, n, kind, sent
    return None


class RunRetrieval:
    def __init__(self, session: zenoh.Session, keys: LineKeys, timeout_s: float, rejected: Counter[str]) -> None:
        """``rejected``: where bad answers are counted, by kind (the intake's, shown in the status)."""
        self._session = session
        self._keys = keys
        self._timeout_s = timeout_s
        self._rejected = rejected

    def listings(self) -> list[StationListing]:
        """Every station's listing of the runs it retains (the stations that answered in time)."""
        out: list[StationListing] = []
        for reply in self._session.get(self._keys.all_station_runs, timeout=self._timeout_s):
            if reply.ok is None:
                continue
            try:
                listing = RetainedRuns.model_validate_json(reply.ok.payload.to_bytes())
            except ValidationError as exc:
                self._rejected["runs"] += 1
                log.warning("rejected a run listing on %s: %s", reply.ok.key_expr, exc.errors()[0]["msg"])
                continue
            out.append(StationListing(listing.station, listing.runs, self._running(reply.ok)))
        return out

    def _running(self, listing: zenoh.Sample) -> frozenset[str] | None:
        """The runs a listing's station says it still makes (its attachment), or None if it does not say."""
        att = listing.attachment
        if att is None:
            return None
        try:
            return frozenset(RunsInProgress.model_validate_json(att.to_bytes()).running)
        except ValidationError as exc:  # the listing itself stands; only what it says of its runs is lost
            self._rejected["runs"] += 1
            log.warning("rejected the runs in progress attached to %s: %s", listing.key_expr, exc.errors()[0]["msg"])
            return None

    def fetch(self, station: str, run_id: str, selection: RunSelection | None = None) -> Fetched:
        """Every message of a retained run in the station's order, or (``selection``) the part of it this
        solver lacks; or why there are none."""
        got: dict[int, Message] = {}
        total: int | None = None
        payload = selection.model_dump_json().encode() if selection is not None else None
        try:
            for reply in self._session.get(self._keys.station_run(station, run_id), timeout=self._timeout_s,
                                           payload=payload, consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    why = reply.err.payload.to_string() if reply.err is not None else "no answer"
                    log.warning("station %s did not replay run %s: %s", station, run_id, printable(why))
                    return Fetched(None, why, answered=reply.err is not None)
                place = _place(reply.ok.attachment)
                if place is None:
                    self._rejected["replay"] += 1
                    att = reply.ok.attachment
                    log.warning("station %s replayed run %s with a message out of place (attachment %r); fetched "
                                "again later", station, run_id, att.to_bytes()[:200] if att is not None else None)
                    return Fetched(None, "a replayed message without its place in the run", answered=True)
                i, _, kind, total = place
                got[i] = (kind, reply.ok.payload.to_bytes())
        except zenoh.ZError as exc:
            log.warning("fetching run %s from station %s failed: %s", run_id, station, exc)
            return Fetched(None, str(exc))
        if total is None or len(got) != total:
            log.warning("station %s replayed %d of %s messages of run %s; fetched again later", station, len(got),
                        total, run_id)
            return Fetched(None, f"{len(got)} of {total} messages replayed")
        return Fetched([got[i] for i in sorted(got)])
