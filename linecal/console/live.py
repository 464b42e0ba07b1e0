"""What the console knows of the line, from the bus: each station's state, liveliness and current batch
(its units from the station's ``run_started`` event: a station's state names no serials), the solver's
reports, the solver's and the results service's liveliness.

A station is who the key says, not what a message claims: a state, event or liveliness token is taken for the
station of the key it came on (``station/<sid>/...``; on a secure line only that station may put there), a
message naming another station is logged (escaped) and dropped, and so is anything of a station outside the
line's list when the console has one (``stations`` of its file). Without a list the console follows at most
``MAX_STATIONS`` station ids.

Zenoh calls the handlers on its own threads; every change goes under one lock and bumps ``version``, which
the server-sent event streams watch. A snapshot is plain JSON data, the same for every browser.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from typing import Any

import zenoh

from shared.errors import BusError, ConfigError
from shared.logtext import printable
from shared.wire.keys import LineKeys, check_chunk, station_of
from shared.wire.messages import EVENT, GimbalState, RunStarted
from shared.wire.results import RunReport

log = logging.getLogger("linecal.console")
#: Station ids a console without a station list follows at most; any further one is ignored (and said once).
MAX_STATIONS = 256


@dataclass
class SlotView:
    serial: str = ""
    #: PASS, FAIL, ERROR, UNRATED, ABORTED, or "" while the unit has no verdict yet.
    verdict: str = ""
    failed_checks: list[str] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)


@dataclass
class StationView:
    station: str
    #: True while the station's liveliness token is on the bus; None before the console heard of it.
    alive: bool | None = None
    state: GimbalState | None = None
    run_id: str | None = None
    #: idle, starting (command accepted), running, fitting (routine done, waiting for the solver), filing
    #: (fitted, records on their way to the results service), done (filed), failed, aborted.
    run_status: str = "idle"
    run_reason: str = ""
    slots: dict[int, SlotView] = field(default_factory=dict)
    #: The units of the current run, in slot order, as far as the console knows them (from the station's
    #: run_started event or the solver's report): the card names any a slot cannot show.
    run_serials: list[str] = field(default_factory=list)
    #: The last run_started heard: (run id, slot -> serial).
    started: tuple[str, dict[int, str]] | None = None
    changed_at: float = 0.0

    def started_serials(self, run_id: str | None) -> dict[int, str]:
        """Slot -> serial of ``run_id`` from its run_started event, or {} if the console did not hear it."""
        return dict(self.started[1]) if self.started is not None and self.started[0] == run_id else {}

    def to_json(self) -> dict[str, Any]:
        return {"station": self.station, "alive": self.alive,
                "state": None if self.state is None else self.state.model_dump(mode="json"),
                "run_id": self.run_id, "run_status": self.run_status, "run_reason": self.run_reason,
                "run_serials": list(self.run_serials),
                "slots": [{"slot": i, "serial": s.serial, "verdict": s.verdict, "failed_checks": s.failed_checks,
                           "reasons": s.reasons} for i, s in sorted(self.slots.items())]}


class LineView:
    """Subscribes to the line on ``session`` and keeps what the pages show. ``close`` undeclares."""

    def __init__(self, session: zenoh.Session, line: str, stations: list[str] | None = None,
                 slots_per_station: int = 2) -> None:
        self.keys = LineKeys(line)
        self.line = line
        self.session = session
        self.slots_per_station = slots_per_station
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self.version = 0
        self.stations: dict[str, StationView] = {}
        #: The line's stations (None: whoever is on the bus, up to ``MAX_STATIONS``).
        self.allowed = frozenset(stations) if stations is not None else None
        #: Messages dropped: of a station outside the list, or naming another station than their key's.
        self.dropped = 0
        self._said_full = False
        self.solvers_alive: set[str] = set()
        self.results_alive = False
        for sid in stations or []:
            self._station(sid)
        k = self.keys
        live = session.liveliness()
        try:
            self._subs: list[Any] = [
                session.declare_subscriber(k.all_stations("state"), self._guard(self._on_state)),
                session.declare_subscriber(k.all_stations("events"), self._guard(self._on_event)),
                session.declare_subscriber(k.solver_reports, self._guard(self._on_report)),
                live.declare_subscriber(k.all_stations("alive"), self._guard(self._on_station_alive), history=True),
                live.declare_subscriber(k.solvers_alive, self._guard(self._on_solver_alive), history=True),
                live.declare_subscriber(k.results_alive, self._guard(self._on_results_alive), history=True),
            ]
        except zenoh.ZError as exc:
            raise BusError(f"the console cannot subscribe to line {line}: {exc}") from exc

    @staticmethod
    def _guard(handler: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def run(sample: zenoh.Sample) -> None:
            try:
                handler(sample)
            except Exception:  # a bad message must not stop Zenoh's thread
                log.exception("console: cannot handle a message on %s", sample.key_expr)
        return run

    def _known(self, sid: str | None, what: str, key: str, claimed: str | None = None) -> str | None:
        """The station a message is taken for (its key's), or None to drop it (under ``_lock``): not a station
        id, outside the line's list, another station than the key's, or one too many without a list."""
        if sid is None:
            self.dropped += 1
            return None
        if claimed is not None and claimed != sid:
            self.dropped += 1
            log.warning("console: dropped a %s on %s that names station %s: a station speaks only for itself",
                        what, printable(key, 200), printable(claimed, 64))
            return None
        try:
            check_chunk(sid, "station id")
        except ConfigError:
            self.dropped += 1
            return None
        if self.allowed is not None:
            if sid in self.allowed:
                return sid
            self.dropped += 1
            log.debug("console: ignored a %s of station %s, not one of the line's", what, sid)
            return None
        if sid not in self.stations and len(self.stations) >= MAX_STATIONS:
            self.dropped += 1
            if not self._said_full:
                self._said_full = True
                log.warning("console: already %d stations on line %s; ignoring %s and any further one (give the "
                            "console its `stations` list)", MAX_STATIONS, self.line, sid)
            return None
        return sid

    def _station(self, sid: str) -> StationView:
        view = self.stations.get(sid)
        if view is None:
            view = self.stations[sid] = StationView(sid, slots={i: SlotView() for i in range(self.slots_per_station)})
        return view

    def _bump(self, view: StationView | None = None) -> None:
        if view is not None:
            view.changed_at = time.monotonic()
        self.version += 1
        self._changed.notify_all()

    # --- handlers (Zenoh threads) ---

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            st = GimbalState.model_validate_json(sample.payload.to_bytes())
        except ValueError:
            return
        key = str(sample.key_expr)
        with self._lock:
            sid = self._known(station_of(key), "state", key, st.station)
            if sid is None:
                return
            view = self._station(sid)
            view.state = st
            if view.alive is None:
                view.alive = True
            if st.run_id is not None and st.run_id != view.run_id and view.run_status in (
                    "idle", "starting", "fitting", "filing", "done", "failed", "aborted"):
                # a run this console did not start (or whose reply it has not had yet)
                if view.run_status != "starting":
                    self._new_batch(view, view.started_serials(st.run_id))
                view.run_id = st.run_id
                view.run_status = "running"
            elif st.run_id is not None and st.run_id == view.run_id and view.run_status == "starting":
                view.run_status = "running"
            elif st.run_id is None and view.run_status == "running":
                view.run_status = "fitting"  # the routine ended; the solver's report follows
            self._bump(view)

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = EVENT.validate_json(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(ev, RunStarted):
            return  # segments and ends: the state and the solver's report say the rest
        serials = {s.slot: s.unit_serial for s in ev.slots}
        key = str(sample.key_expr)
        with self._lock:
            sid = self._known(station_of(key), "run_started event", key, ev.station)
            if sid is None:
                return
            view = self._station(sid)
            view.started = (ev.run_id, serials)
            if view.run_id == ev.run_id:
                for i, serial in serials.items():
                    slot = view.slots.setdefault(i, SlotView())
                    slot.serial = slot.serial or serial
                view.run_serials = [serials[i] for i in sorted(serials)]
            elif view.run_status != "starting":
                # a run this console did not start (the station's state with its run id may come first or next)
                self._new_batch(view, serials)
                view.run_id = ev.run_id
                view.run_status = "running"
            self._bump(view)

    def _on_report(self, sample: zenoh.Sample) -> None:
        try:
            rep = RunReport.model_validate_json(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            # the solver's report names the station (only the solver may publish reports on a secure line)
            sid = self._known(rep.station, "report", str(sample.key_expr))
            if sid is None:
                return
            view = self._station(sid)
            if view.run_id not in (None, rep.run_id) and view.run_status in ("starting", "running"):
                return  # a late report of an older run: the card shows the current batch
            if view.run_id is not None and view.run_id != rep.run_id:
                # a run the card has not followed (the console came later): the slots shown are of another
                self._new_batch(view, view.started_serials(rep.run_id))
            view.run_id = rep.run_id
            view.run_reason = rep.reason
            if rep.units:
                view.run_serials = [u.unit_serial for u in sorted(rep.units, key=lambda u: u.slot)]
                # "fitted": verdicts known, records on their way; "filed": every one stored; "failed" with
                # units: some unit was rejected or failed, the others may be filed
                view.run_status = {"fitted": "filing", "filed": "done"}.get(rep.status, "failed")
                for u in rep.units:
                    slot = view.slots.setdefault(u.slot, SlotView())
                    slot.serial = u.unit_serial
                    bad = u.status in ("rejected", "failed")
                    slot.verdict = "ERROR" if bad else u.verdict.value
                    slot.failed_checks = list(u.failed_checks)
                    slot.reasons = list(u.reasons) + ([f"not filed: {u.status}"] if bad else [])
            else:
                aborted = rep.aborted
                view.run_status = "aborted" if aborted else "failed"
                if rep.serials:
                    view.run_serials = list(rep.serials)
                if rep.serials and not any(s.serial for s in view.slots.values()) and len(rep.serials) == len(
                        view.slots):
                    # the report names the units without their slots: in slot order, which is certain only
                    # when every slot held one; otherwise the card lists them beside the slots
                    for slot, serial in zip((view.slots[i] for i in sorted(view.slots)), rep.serials, strict=True):
                        slot.serial = serial
                named = set(rep.serials)
                for slot in view.slots.values():
                    if slot.serial and (not named or slot.serial in named):
                        slot.verdict = "ABORTED" if aborted else "ERROR"
                        slot.reasons = [rep.reason]
            self._bump(view)

    def _on_station_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            sid = self._known(station_of(key), "liveliness token", key)
            if sid is None:
                return
            view = self._station(sid)
            view.alive = sample.kind != zenoh.SampleKind.DELETE
            self._bump(view)

    def _on_solver_alive(self, sample: zenoh.Sample) -> None:
        wid = str(sample.key_expr).split("/")[-2]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.solvers_alive.discard(wid)
            else:
                self.solvers_alive.add(wid)
            self._bump()

    def _on_results_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.results_alive = sample.kind != zenoh.SampleKind.DELETE
            self._bump()

    # --- from the web application ---

    @staticmethod
    def _new_batch(view: StationView, serials: dict[int, str]) -> None:
        slots = max([len(view.slots), *(i + 1 for i in serials)])
        view.slots = {i: SlotView(serial=serials.get(i, "")) for i in range(slots)}
        view.run_reason = ""
        view.run_serials = [serials[i] for i in sorted(serials) if serials[i]]

    def batch_started(self, sid: str, serials: dict[int, str], run_id: str) -> None:
        """The station accepted a start: the card shows these serials, without verdicts, until the report."""
        with self._lock:
            view = self._station(sid)
            self._new_batch(view, serials)
            view.run_id = run_id or None
            view.run_status = "starting"
            self._bump(view)

    def slots_of(self, sid: str) -> int:
        with self._lock:
            view = self.stations.get(sid)
            return len(view.slots) if view is not None else self.slots_per_station

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {"line": self.line, "version": self.version,
                    "stations": [v.to_json() for _, v in sorted(self.stations.items())],
                    "solver": {"alive": bool(self.solvers_alive), "workers": sorted(self.solvers_alive)},
                    "results": {"alive": self.results_alive}}

    def wait_change(self, since: int, timeout_s: float) -> int:
        """Block until ``version`` differs from ``since`` or the timeout; returns the version."""
        with self._changed:
            self._changed.wait_for(lambda: self.version != since, timeout_s)
            return self.version

    def station_state(self, sid: str) -> GimbalState | None:
        with self._lock:
            view = self.stations.get(sid)
            return None if view is None else view.state

    def close(self) -> None:
        for sub in self._subs:
            with suppress(zenoh.ZError):
                sub.undeclare()
        self._subs = []


def snapshot_json(view: LineView) -> str:
    return json.dumps(view.snapshot(), separators=(",", ":"))
