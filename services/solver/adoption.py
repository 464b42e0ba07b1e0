"""Adoption from retention: nothing is lost to a solver crash, since a station keeps each run's messages until
its final report (``stations.retention``). The adopter asks every station for the runs it retains (at start,
when a solver leaves or a station comes back, and every ``adopt_interval_s``); it fetches the ones this
solver owns and knows nothing of and replays them into the intake, the routine not running again, and sends
again a final report that a station missed, and the ``fitted`` report of a run it holds for the verification
that the station lists as ``verifying`` (a station started again during the wait for the fit missed it)."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable

import zenoh
from pydantic import ValidationError

from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.intake import StationIntake
from services.solver.ledger import RunLedger, RunState
from shared.logtext import printable
from shared.wire.keys import LineKeys
from shared.wire.results import RetainedRuns, RunReport

log = logging.getLogger("linecal.solver")


class Adopter:
    def __init__(self, session: zenoh.Session, config: SolverConfig, ledger: RunLedger, counters: Counters,
                 owns: Callable[[str, str], bool], publish: Callable[[RunReport], None],
                 alive: Callable[[], str], die: Callable[[str], None]) -> None:
        """``alive``: why the solver cannot go on ("" while it can: its session and its batch thread)."""
        self.config = config
        self.keys = LineKeys(config.line)
        self._session = session
        self._ledger = ledger
        self._counters = counters
        self._owns = owns
        self._publish = publish
        self._alive = alive
        self._die = die
        self.intake: StationIntake | None = None
        #: Set to sweep the stations at once (a solver left, a station came back, a run taken up midway).
        self.sweep = threading.Event()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="solver adopt", daemon=True)

    def start(self, intake: StationIntake) -> None:
        self.intake = intake
        self.sweep.set()
        self._thread.start()

    def _loop(self) -> None:
        last = 0.0
        while not self._closing.is_set():
            wanted = self.sweep.wait(1.0)
            if self._closing.is_set():
                return
            if reason := self._alive():
                self._die(reason)
                return
            if not wanted and time.monotonic() - last < self.config.adopt_interval_s:
                continue
            self.sweep.clear()
            last = time.monotonic()
            try:
                self.adopt()
            except Exception:  # a bad answer must not end the sweeps; the next one tries again
                log.exception("asking the stations for their retained runs failed")

    def adopt(self) -> int:
        """Ask every station for the runs it retains; fetch and fit the ones this solver owns and knows
        nothing of; send again a final report a station missed. Returns the number of runs fetched."""
        intake = self.intake
        assert intake is not None, "the adopter adopts once started"
        listings: list[RetainedRuns] = []
        for reply in self._session.get(self.keys.all_station_runs, timeout=self.config.fetch_timeout_s):
            if reply.ok is None:
                continue
            try:
                listings.append(RetainedRuns.model_validate_json(reply.ok.payload.to_bytes()))
            except ValidationError as exc:
                intake.rejected["runs"] += 1
                log.warning("rejected a run listing on %s: %s", reply.ok.key_expr, exc.errors()[0]["msg"])
        fetched = 0
        for listing in listings:
            for run in listing.runs:
                key = (listing.station, run.run_id)
                final = self._ledger.final_report(key)
                state = self._ledger.state(key)
                if final is not None:
                    self._counters.count("reports_repeated")
                    self._publish(final)
                    continue
                if state is RunState.HELD and run.state == "verifying":
                    self._fit_again(key)
                    continue
                if state in (RunState.HELD, RunState.FILING) or self._ledger.fetched(key) or not self._owns(*key):
                    continue
                if intake.assembler.knows(*key) and key not in intake.partial:
                    continue  # followed here from its start
                messages = self._fetch(*key)
                if messages is None:
                    self._counters.count("fetches_failed")
                    continue
                if intake.replay(listing.station, messages):
                    self._ledger.note_fetched(key)
                    fetched += 1
                    self._counters.count("runs_fetched")
                    log.info("run %s of station %s fetched from the station (%d messages%s)", run.run_id,
                             listing.station, len(messages), "" if run.complete else ", in progress")
        return fetched

    def _fit_again(self, key: tuple[str, str]) -> None:
        """The held run's ``fitted`` report once more, for its station's verification: the station holds it
        (``verifying``) and has its parameters only from that report, which it may have missed."""
        units = self._ledger.held_units(key)
        if units is None:  # released meanwhile
            return
        self._counters.count("reports_repeated")
        log.info("run %s of station %s: the station is verifying it; its fit is sent again", key[1], key[0])
        self._publish(RunReport(station=key[0], run_id=key[1], status="fitted", units=units,
                                worker=self.config.worker))

    def _fetch(self, station: str, run_id: str) -> list[tuple[str, bytes]] | None:
        """Every message of a retained run in the station's order, or None if the replay is incomplete."""
        assert self.intake is not None
        got: dict[int, tuple[str, bytes]] = {}
        total: int | None = None
        try:
            for reply in self._session.get(self.keys.station_run(station, run_id), timeout=self.config.fetch_timeout_s,
                                           consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    log.warning("station %s did not replay run %s: %s", station, run_id,
                                printable(reply.err.payload.to_string()) if reply.err is not None else "no answer")
                    return None
                att = reply.ok.attachment
                meta = json.loads(att.to_bytes()) if att is not None else {}
                i, n, kind = meta.get("i"), meta.get("n"), meta.get("kind")
                if not (isinstance(i, int) and isinstance(n, int) and 0 <= i < n and kind in ("events", "samples")):
                    self.intake.rejected["replay"] += 1
                    log.warning("station %s replayed run %s with a message out of place (%r); fetched again later",
                                station, run_id, meta)
                    return None
                total = n
                got[i] = (kind, reply.ok.payload.to_bytes())
        except (zenoh.ZError, ValueError) as exc:
            log.warning("fetching run %s from station %s failed: %s", run_id, station, exc)
            return None
        if total is None or len(got) != total:
            log.warning("station %s replayed %d of %s messages of run %s; fetched again later", station, len(got),
                        total, run_id)
            return None
        return [got[i] for i in range(total)]

    def close(self) -> None:
        self._closing.set()
        self.sweep.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.config.fetch_timeout_s + 5)
