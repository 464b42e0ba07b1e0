"""The verification hold: a fitted run whose routine ends with a verification phase is held after its fit. Its
``fitted`` report gives each passing (or unrated) unit the parameters to write; the station writes them into
the units and reads them back at the verification poses, and only its ``RunVerified`` (or
``verify_timeout_s`` without it) adds the ``verify_*`` checks to the records
(``services/calibration/verification.py``) and releases them to filing. A ``RunVerified`` that comes before
the fit is done (a run fetched again, whose replay holds it) waits in the ledger for the run.

A verification that cannot come any more ends the hold at once, the units filed as not verified with the
reason: the station came back on the bus without the run (it restarted after its routine), says it does
not go on with it, retains it complete without a verification, aborted it, or left the bus and has not come
back within ``rejoin_grace_s``. A station back after a blip is sent the ``fitted`` report again (it may have
been lost while it was away).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from services.calibration.verification import VERIFICATION_FILE, verification_csv, verify_unit
from services.solver.assembler import RunReady
from services.solver.config import SolverConfig
from services.solver.counters import Counters
from services.solver.ledger import Held, RunKey, RunLedger, VerifyTurn
from services.solver.presence import StationPresence
from services.solver.records import parameters_to_write, station_seconds, store_requests
from shared.limits import Limits, Window
from shared.product import Product
from shared.records import CalibrationRecord, Verdict
from shared.wire.messages import RunAborted, RunVerified, SlotVerification
from shared.wire.results import RetainedRun, RunReport, StoreRequest, UnitReport

log = logging.getLogger("linecal.solver")

#: Files a run's records: (key, run, units, requests, whether its ``fitted`` report is still to be sent).
FileRun = Callable[[RunKey, RunReady, dict[str, UnitReport], list[StoreRequest], bool], None]


@dataclass(frozen=True)
class Listed:
    """What a station's retained runs say of a held run: its verification is to be fetched (the station
    retains the run complete), it will not come (``end``: why), or the ``fitted`` report is to be sent
    again (the station came back while it waited for it); all False: wait on."""

    fetch: bool = False
    end: str = ""
    resend: bool = False


class VerificationHold:
    def __init__(self, config: SolverConfig, ledger: RunLedger, counters: Counters,
                 report: Callable[[RunReport], None], file: FileRun, owns: Callable[[str, str], bool],
                 presence: StationPresence) -> None:
        self.config = config
        self._ledger = ledger
        self._counters = counters
        self._report = report
        self._file = file
        self._owns = owns
        self._presence = presence
        #: Per held run, how often its station had come on the bus when it was held (or last sent the report).
        self._arrivals: dict[RunKey, int] = {}
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._timer = threading.Thread(target=self._timeouts, name="solver verify timeouts", daemon=True)
        self._timer.start()

    def hold(self, run: RunReady, product: Product | None, units: dict[str, UnitReport],
             records: list[CalibrationRecord]) -> Callable[[list[StoreRequest]], None]:
        """Report the fit with each verifiable unit's parameters, and keep the records until the station's
        ``RunVerified`` (or the timeout). What returns attaches their dataset files once made (the run's
        release makes them itself if it comes first)."""
        key = (run.started.station, run.started.run_id)
        for rec in records:
            if (params := parameters_to_write(rec)) is not None:
                units[rec.unit_serial] = units[rec.unit_serial].model_copy(update={"parameters": params})
        given = sum(u.parameters is not None for u in units.values())
        with self._lock:
            self._arrivals[key] = self._presence.arrivals(key[0])
        held = Held(run, product, units, [], time.monotonic(), records)
        early = self._ledger.hold(key, held)
        self._report(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(units.values())))
        log.info("run %s of station %s fitted; %d of %d unit(s) given parameters, waiting for the station's "
                 "verification", key[1], key[0], given, len(units))
        if early is not None:
            self.on_verified(key[0], early, True)

        def attach(requests: list[StoreRequest]) -> None:
            held.requests = requests

        return attach

    def on_verified(self, station: str, event: RunVerified, replayed: bool) -> None:
        """From the intake's thread: a station's verification of a run."""
        key = (station, event.run_id)
        turn, held = self._ledger.verified(key, event, replayed or self._owns(*key))
        if turn is VerifyTurn.IGNORED:
            self._counters.count("verifications_ignored")  # another solver's, or this one filed it
        elif turn is VerifyTurn.EARLY:
            self._counters.count("verifications_early")  # its fit is not done yet (a run fetched again)
        elif held is not None:
            self._counters.count("runs_verified")
            self._release(key, held, event)

    def on_aborted(self, station: str, event: RunAborted) -> None:
        """From the intake's thread: a station aborted a run after its fit (it will not verify it)."""
        self.end((station, event.run_id), f"station {station} aborted run {event.run_id} during its verification "
                                          f"({event.reason})")

    def judge(self, key: RunKey, kept: RetainedRun | None, made: bool | None = None) -> Listed:
        """What the station's listing of its retained runs says of the held run: ``kept``, its entry (None if
        it is not listed), and ``made``, whether the station says it goes on with it (None: it does not say)."""
        station, run_id = key
        with self._lock:
            seen = self._arrivals.get(key)
            now = self._presence.arrivals(station)
            rejoined = seen is not None and now > seen
            if rejoined:
                self._arrivals[key] = now
        if seen is None or self._ledger.held(key) is None:
            return Listed()
        if kept is None:
            return Listed(end=f"station {station} came back on the bus without run {run_id} (it restarted after its "
                              "routine): its verification will not come") if rejoined else Listed()
        if kept.complete:
            return Listed(fetch=True)
        if kept.state == "abandoned":
            return Listed(end=f"station {station} gave up run {run_id}: {kept.reason or 'no reason given'}")
        if kept.state == "verifying" and made is False:
            # a station started again that kept the run on disk takes up its verification: it needs the fit,
            # which it may have missed while it was down
            return Listed(resend=True)
        if made is False:
            return Listed(end=f"station {station} does not go on with run {run_id} (it restarted after its routine): "
                              "its verification will not come")
        return Listed(resend=rejoined)

    def fitted_again(self, key: RunKey) -> None:
        """Send the held run's ``fitted`` report again (its station may have missed it)."""
        held = self._ledger.held(key)
        if held is not None:
            self._counters.count("fitted_reports_repeated")
            self._report(RunReport(station=key[0], run_id=key[1], status="fitted", units=list(held.units.values())))

    def end(self, key: RunKey, why: str) -> bool:
        """The run's verification will not come (``why``): its units are filed as not verified now. False if
        the run is not held (released already, or never held here)."""
        held = self._ledger.release(key)
        if held is None:
            return False
        self._counters.count("verifications_ended")
        log.warning("run %s of station %s: %s; its units are filed as not verified", key[1], key[0], why)
        self._release(key, held, None, why)
        return True

    def _timeouts(self) -> None:
        period_s = min(1.0, self.config.verify_timeout_s / 4, self.config.rejoin_grace_s / 4)
        while not self._closing.wait(period_s):
            for key in self._ledger.held_keys():
                gone_s = self._presence.gone_for(key[0])
                if gone_s is not None and gone_s > self.config.rejoin_grace_s:
                    try:
                        self.end(key, f"station {key[0]} left the bus during the verification of run {key[1]} and has "
                                      f"not come back within rejoin_grace_s = {self.config.rejoin_grace_s:g} s")
                    except Exception:  # that run only
                        log.exception("filing run %s of station %s after its station left failed", key[1], key[0])
            for key, held in self._ledger.expire(time.monotonic(), self.config.verify_timeout_s):
                self._counters.count("verifications_timed_out")
                log.warning("run %s of station %s: no verification within %g s; its units are filed as not "
                            "verified", key[1], key[0], self.config.verify_timeout_s)
                try:
                    self._release(key, held, None)
                except Exception:  # that run only: the timer goes on for the others
                    log.exception("filing run %s of station %s after its verification timed out failed", key[1],
                                  key[0])

    def _release(self, key: RunKey, held: Held, event: RunVerified | None, why: str = "") -> None:
        """Add the verification to every verified unit's record, then hand the records over; without one
        (``event`` None), ``why`` none came (default: not within ``verify_timeout_s``)."""
        with self._lock:
            self._arrivals.pop(key, None)
        slots = {s.slot: s for s in event.slots} if event is not None else {}
        limits = held.product.limits().checks if held.product is not None else Limits().checks
        lsb = held.product.writer.output_lsb if held.product is not None and held.product.writer else None
        rates = {s.slot: s.rate_hz for s in held.run.started.slots}
        # what the station would have read: the unit's own output with a writer, else raw counts
        output: Literal["unit", "raw"] = "unit" if lsb is not None else "raw"
        requests: list[StoreRequest] = []
        verify_doc = held.run.started.routine.get("verify")
        expected = len(verify_doc.get("poses_deg", [])) if isinstance(verify_doc, dict) else 0
        for req in held.requests or store_requests(held.records, held.run.datasets):
            rec = req.record
            slot = self._verified_slot(key[0], rec, held, event, slots, output, expected, why)
            if slot is None:  # it fails already: nothing was to be written
                requests.append(req)
                continue
            try:
                verification, checks = verify_unit(slot, rec, lsb, rates[rec.slot],
                                                   held.run.started.mounting_deg, self.config.fit.accel_field,
                                                   self.config.fit.mag_field, limits)
            except Exception as exc:  # a verification that cannot be computed is none: that unit fails
                log.exception("run %s unit %s: computing its verification failed", key[1], rec.unit_serial)
                verification = None
                checks = [Window().check("verification", None, detail=(
                    f"the solver could not compute the verification ({type(exc).__name__}: {exc}); see its log"))]
            all_checks = [*rec.checks, *checks]
            if verification is not None and event is not None:
                verification = verification.model_copy(update={"fit_wait_s": event.fit_wait_s})
            cycle_s = station_seconds(held.run.started.t_s, event.t_s) if event is not None else rec.cycle_s
            record = rec.model_copy(update={
                "verification": verification, "checks": all_checks, "cycle_s": cycle_s,
                "verdict": CalibrationRecord.overall([rec.accel, rec.mag, rec.gyro], all_checks,
                                                     rated=held.product is not None)})
            files = dict(req.files)
            if verification is not None and verification.poses:
                files[VERIFICATION_FILE] = verification_csv(verification)
            requests.append(StoreRequest(record=record, files=files))
            unit = held.units[rec.unit_serial]
            failed = [c for c in checks if c.failed]
            held.units[rec.unit_serial] = unit.model_copy(update={
                "verdict": record.verdict, "failed_checks": record.failed_checks(),
                "reasons": unit.reasons + [f"verification: {c.name}: {c.detail}" for c in failed
                                           if c.name == "verification"]})
        self._file(key, held.run, held.units, requests, False)

    def _verified_slot(self, station: str, rec: CalibrationRecord, held: Held, event: RunVerified | None,
                       slots: dict[int, SlotVerification], output: Literal["unit", "raw"],
                       expected: int, why: str = "") -> SlotVerification | None:
        """What the station's verification says of the unit, or why it says nothing that counts (then its
        checks fail); None for a unit that was not to be written (it fails already)."""
        def unverified(reason: str) -> SlotVerification:
            return SlotVerification(slot=rec.slot, unit_serial=rec.unit_serial, output=output, reason=reason)

        if held.units[rec.unit_serial].parameters is None:
            if rec.verdict in (Verdict.PASS, Verdict.UNRATED):  # good numbers that could not be written
                return unverified("its calibration has an axis without a gain or bias, so no parameters could be "
                                  "written into the unit: it was not verified")
            return None
        if event is None:
            why = why or f"no verification from station {station} within {self.config.verify_timeout_s:g} s"
            return unverified(f"{why}; the unit was not verified: test it again")
        slot = slots.get(rec.slot)
        if slot is None or slot.unit_serial != rec.unit_serial:
            found = (f"no slot {rec.slot}" if slot is None else
                     f"unit {slot.unit_serial!r} in slot {rec.slot}, not {rec.unit_serial!r}")
            why = f" ({event.reason})" if event.reason else ""
            return unverified(f"station {station}'s verification has {found}{why}; the unit was not verified: "
                              "test it again")
        if slot.skipped:  # the station was told to verify it: not doing so is no verification
            return slot.model_copy(update={"skipped": False, "reason": slot.reason or "the station skipped it"})
        if not slot.reason and (event.reason or len(slot.poses) < expected):
            # cut short (an abort, a device): what was measured is checked, but it is no whole verification
            return slot.model_copy(update={"reason": event.reason or (
                f"{len(slot.poses)} of the routine's {expected} verification poses measured")})
        return slot

    def close(self) -> None:
        self._closing.set()
        self._timer.join(timeout=5)

