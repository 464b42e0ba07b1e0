"""Adoption from retention: nothing is lost to a solver crash, since a station keeps each run's messages until
its final report (``stations.retention``). The adopter asks every station for the runs it retains (at start,
when a solver leaves or a station comes back, and every ``adopt_interval_s``); it fetches the ones this
solver owns and knows nothing of and replays them into the intake, the routine not running again, and sends
again a final report that a station missed. It also sends the assembler's asks for the parts a run lacks
(``Repair``: exactly the missing segments and blocks) and hands the answers back, and judges the runs held for
their verification by what their station retains (``services.solver.verification_hold``): a verification
the station retains is fetched, one that will not come ends the wait, and a station started again that
lists the run as ``verifying`` (kept on its disk) is sent its ``fitted`` report again."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from contextlib import suppress

import zenoh
from pydantic import ValidationError

from services.solver.assembler import Repair
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.intake import StationIntake
from services.solver.ledger import RunKey, RunLedger, RunState
from services.solver.retrieval import RunRetrieval, StationListing
from services.solver.verification_hold import VerificationHold
from shared.wire.keys import LineKeys
from shared.wire.messages import EVENT, RunAborted, RunVerified
from shared.wire.results import RetainedRun, RunReport, RunSelection

log = logging.getLogger("linecal.solver")


class Adopter:
    def __init__(self, session: zenoh.Session, config: SolverConfig, ledger: RunLedger, counters: Counters,
                 owns: Callable[[str, str], bool], publish: Callable[[RunReport], None],
                 alive: Callable[[], str], die: Callable[[str], None], hold: VerificationHold) -> None:
        """``alive``: why the solver cannot go on ("" while it can: its session and its batch thread);
        ``hold``: the runs waiting for their verification, judged by their station's listing too."""
        self.config = config
        self.keys = LineKeys(config.line)
        self._session = session
        self._ledger = ledger
        self._counters = counters
        self._owns = owns
        self._publish = publish
        self._alive = alive
        self._die = die
        self._hold = hold
        self.intake: StationIntake | None = None
        self._retrieval: RunRetrieval | None = None
        #: Set to sweep the stations at once (a solver left, a station came back, a run taken up midway).
        self._sweep = threading.Event()
        #: Asks for the parts runs lack (from the assembler), sent before any sweep.
        self._repairs: queue.SimpleQueue[Repair] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="solver adopt", daemon=True)

    def start(self, intake: StationIntake) -> None:
        self.intake = intake
        self._retrieval = RunRetrieval(self._session, self.keys, self.config.fetch_timeout_s, intake.rejected)
        self.request_sweep()
        self._thread.start()

    def request_sweep(self) -> None:
        """Sweep the stations as soon as the adopter can (from any thread)."""
        self._sweep.set()
        self._wake.set()

    def repair(self, repair: Repair) -> None:
        """Ask a run's station for the parts the run lacks (from the intake's thread: only queued)."""
        self._repairs.put(repair)
        self._wake.set()

    def _loop(self) -> None:
        last = 0.0
        while not self._closing.is_set():
            self._wake.wait(1.0)
            self._wake.clear()
            if self._closing.is_set():
                return
            if reason := self._alive():
                self._die(reason)
                return
            self._send_repairs()
            if not self._sweep.is_set() and time.monotonic() - last < self.config.adopt_interval_s:
                continue
            self._sweep.clear()
            last = time.monotonic()
            try:
                self.adopt()
            except Exception:  # a bad answer must not end the sweeps; the next one tries again
                log.exception("asking the stations for their retained runs failed")

    def _send_repairs(self) -> None:
        assert self._retrieval is not None and self.intake is not None
        while not self._closing.is_set():
            try:
                repair = self._repairs.get_nowait()
            except queue.Empty:
                return
            got = self._retrieval.fetch(repair.station, repair.run_id, repair.held)
            answered = got.messages is not None or got.answered
            self._counters.count("repairs_answered" if answered else "repairs_unanswered")
            self.intake.repaired(repair, got)

    def adopt(self) -> int:
        """Ask every station for the runs it retains; fetch and fit the ones this solver owns and knows
        nothing of; send again a final report a station missed. Returns the number of runs fetched. A run
        whose answer is bad is skipped (fetched again at the next sweep): the others are still asked for."""
        assert self._retrieval is not None and self.intake is not None, "the adopter adopts once started"
        fetched = 0
        for listing in self._retrieval.listings():
            self.intake.listed(listing)  # its runs being assembled here are judged by it
            self._judge_held(listing)
            for run in listing.runs:
                try:
                    fetched += self._adopt(listing.station, run)
                except Exception:  # a bug on one run's answer must not cost the runs listed after it
                    self._counters.count("fetches_failed")
                    log.exception("adopting run %s of station %s failed; it is asked for again at the next sweep",
                                  run.run_id, listing.station)
        return fetched

    def _judge_held(self, listing: StationListing) -> None:
        """The station's runs waiting here for their verification, against what it retains: a verification
        it retains is fetched, one that will not come ends the wait, a station back after a blip is sent the
        ``fitted`` report again."""
        assert self._retrieval is not None
        kept = {r.run_id: r for r in listing.runs}
        for key in self._ledger.held_keys(listing.station):
            try:
                said = self._hold.judge(key, kept.get(key[1]), listing.still_made(key[1]))
                if said.resend:
                    self._hold.fitted_again(key)
                elif said.end:
                    self._hold.end(key, said.end)
                elif said.fetch:
                    self._fetch_verification(key)
            except Exception:  # that run only: it is judged again at the next sweep
                log.exception("judging held run %s of station %s by its listing failed", key[1], key[0])

    def _fetch_verification(self, key: RunKey) -> None:
        """A held run its station retains complete: its last word (the verification, or an abort) fetched."""
        assert self._retrieval is not None
        got = self._retrieval.fetch(*key, RunSelection(events_only=True))
        if got.messages is None:
            self._counters.count("fetches_failed")
            return
        for kind, payload in got.messages:
            if kind != "events":
                continue
            with suppress(ValidationError):
                event = EVENT.validate_json(payload)
                if isinstance(event, RunVerified) and event.run_id == key[1]:
                    self._hold.on_verified(key[0], event, True)
                    return
                if isinstance(event, RunAborted) and event.run_id == key[1]:
                    self._hold.on_aborted(key[0], event)
                    return
        self._hold.end(key, f"station {key[0]} retains run {key[1]} complete without a verification")

    def _adopt(self, station: str, run: RetainedRun) -> int:
        """One retained run: its final report sent again, or fetched and replayed if this solver should have
        it and does not; 1 if it was fetched."""
        intake, retrieval = self.intake, self._retrieval
        assert intake is not None and retrieval is not None
        key = (station, run.run_id)
        final = self._ledger.final_report(key)
        if final is not None:
            self._counters.count("reports_repeated")
            self._publish(final)
            return 0
        if self._ledger.state(key) in (RunState.HELD, RunState.FILING) or self._ledger.fetched(key) \
                or not self._owns(*key):
            return 0
        if intake.assembler.knows(*key) and key not in intake.partial:
            return 0  # followed here from its start
        got = retrieval.fetch(*key)
        if got.messages is None:
            self._counters.count("fetches_failed")
            return 0
        if not intake.replay(station, got.messages):
            return 0
        self._ledger.note_fetched(key)
        self._counters.count("runs_fetched")
        log.info("run %s of station %s fetched from the station (%d messages%s)", run.run_id, station,
                 len(got.messages), "" if run.complete else ", in progress")
        return 1

    def close(self) -> None:
        self._closing.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.config.fetch_timeout_s + 5)
