"""The run ledger: where each run this solver fitted is in its life, and every move from one place to the next,
under one lock, whichever thread makes it (the batch thread hands runs over, the intake's thread brings
verifications, a delivery thread acknowledgements, the timer the verifications that never came).

    (fitted) --hold--> HELD --release--> FILING --finish--> FINAL
    (fitted) --file--------------------> FILING
    (failed) --final-----------------------------------------> FINAL

- HELD: fitted, with a verification phase: its records wait for the station's ``RunVerified`` (or the
  timeout, or the word that it will not come: the station restarted, or is gone). A verification that comes
  before the run is held (a run fetched again, whose replay holds it) is kept, bounded, and given to the run
  when it is held.
- FILING: its records are with the delivery; it waits for the results service's acknowledgement of each unit.
- FINAL: its final report (``filed`` or ``failed``) is kept, bounded, to send again to a station that missed it.

A run final already may be filed again (a station replayed it to a solver that restarted: the results store
acknowledges the records as duplicates).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

from services.solver.assembler import RunReady
from shared.errors import LinecalError
from shared.product import Product
from shared.records import CalibrationRecord
from shared.wire.messages import RunVerified
from shared.wire.results import RunReport, StoreRequest, UnitReport

RunKey = tuple[str, str]  # (station, run id)

#: Final reports remembered, to send again to a station that still retains the run (it missed the report).
FINALS_KEPT = 4096
#: Verifications kept that came before their run was held (bounded: the oldest are forgotten).
EARLY_KEPT = 256


class RunState(StrEnum):
    HELD = "held"
    FILING = "filing"
    FINAL = "final"


#: Every move the ledger makes: from a state (None: a run it holds nothing of) to the next.
TRANSITIONS: dict[RunState | None, frozenset[RunState]] = {
    None: frozenset({RunState.HELD, RunState.FILING, RunState.FINAL}),
    RunState.HELD: frozenset({RunState.FILING}),
    RunState.FILING: frozenset({RunState.FINAL}),
    RunState.FINAL: frozenset({RunState.HELD, RunState.FILING, RunState.FINAL}),
}


class LedgerError(LinecalError):
    """A move the run's life does not have (a bug of the solver, never the stations')."""


@dataclass
class Held:
    """A fitted run with a verification phase, waiting for the station's ``RunVerified``."""

    run: RunReady
    product: Product | None
    #: Each unit's report; those given ``parameters`` to write are the ones verified.
    units: dict[str, UnitReport]
    #: The records with their dataset files; empty until they are made (after every run of the batch heard
    #: its fit), when the records alone are here.
    requests: list[StoreRequest]
    fitted_at: float
    records: list[CalibrationRecord] = field(default_factory=list)


@dataclass
class Filing:
    """A fitted run waiting for the results service's acknowledgements."""

    units: dict[str, UnitReport]
    pending: set[str] = field(default_factory=set)


class VerifyTurn(StrEnum):
    """What a verification does to the ledger."""

    RELEASE = "release"  # the run was held: it is released to filing
    EARLY = "early"  # the run is not held yet: kept for it
    IGNORED = "ignored"  # another solver's run, or one this solver filed already


class RunLedger:
    def __init__(self, finals_kept: int = FINALS_KEPT, early_kept: int = EARLY_KEPT) -> None:
        self._lock = threading.Lock()
        self._finals_kept = finals_kept
        self._early_kept = early_kept
        self._held: dict[RunKey, Held] = {}
        self._filing: dict[RunKey, Filing] = {}
        self._finals: OrderedDict[RunKey, RunReport] = OrderedDict()
        self._early: OrderedDict[RunKey, RunVerified] = OrderedDict()
        #: Runs fetched from their station and handed to the intake: not fetched twice.
        self._fetched: OrderedDict[RunKey, None] = OrderedDict()

    # -- looking --------------------------------------------------------------------------------------------
    def _state(self, key: RunKey) -> RunState | None:
        if key in self._held:
            return RunState.HELD
        if key in self._filing:
            return RunState.FILING
        return RunState.FINAL if key in self._finals else None

    def state(self, key: RunKey) -> RunState | None:
        with self._lock:
            return self._state(key)

    def final_report(self, key: RunKey) -> RunReport | None:
        with self._lock:
            return self._finals.get(key)

    def held_units(self, key: RunKey) -> list[UnitReport] | None:
        """The unit reports of a held run, as its ``fitted`` report gave them (the parameters to write); None
        if the run is not held."""
        with self._lock:
            held = self._held.get(key)
            return list(held.units.values()) if held is not None else None

    def held_runs(self) -> list[str]:
        with self._lock:
            return sorted(rid for _, rid in self._held)

    def held_keys(self, station: str | None = None) -> list[RunKey]:
        """The runs held for their verification (of ``station`` only, if given)."""
        with self._lock:
            return [k for k in self._held if station is None or k[0] == station]

    def held(self, key: RunKey) -> Held | None:
        with self._lock:
            return self._held.get(key)

    def filing_runs(self) -> list[str]:
        with self._lock:
            return sorted(rid for _, rid in self._filing)

    def fetched(self, key: RunKey) -> bool:
        with self._lock:
            return key in self._fetched

    def note_fetched(self, key: RunKey) -> None:
        with self._lock:
            self._fetched[key] = None
            while len(self._fetched) > self._finals_kept:
                self._fetched.popitem(last=False)

    # -- moving ---------------------------------------------------------------------------------------------
    def _move(self, key: RunKey, to: RunState) -> None:
        now = self._state(key)
        if to not in TRANSITIONS[now]:
            raise LedgerError(f"run {key[1]} of station {key[0]} cannot go from {now or 'nothing'} to {to}")
        self._held.pop(key, None)
        self._filing.pop(key, None)

    def hold(self, key: RunKey, held: Held) -> RunVerified | None:
        """The run waits for its verification; the verification that came before it, if one did."""
        with self._lock:
            self._move(key, RunState.HELD)
            self._held[key] = held
            return self._early.pop(key, None)

    def verified(self, key: RunKey, event: RunVerified, adoptable: bool) -> tuple[VerifyTurn, Held | None]:
        """A station's verification: the held run it releases, or kept for a run not held yet (``adoptable``:
        the run is this solver's, or fetched again), or ignored."""
        with self._lock:
            held = self._held.get(key)
            if held is not None:
                self._move(key, RunState.FILING)
                self._filing[key] = Filing(dict(held.units))  # filled by ``file`` once its records are made
                return VerifyTurn.RELEASE, held
            if self._state(key) is not None or not adoptable:
                return VerifyTurn.IGNORED, None
            self._early[key] = event
            while len(self._early) > self._early_kept:
                self._early.popitem(last=False)
            return VerifyTurn.EARLY, None

    def expire(self, now: float, timeout_s: float) -> list[tuple[RunKey, Held]]:
        """The held runs whose verification did not come within ``timeout_s`` of their fit, released."""
        with self._lock:
            return [(key, self._release(key)) for key in [k for k, h in self._held.items()
                                                          if now - h.fitted_at > timeout_s]]

    def release(self, key: RunKey) -> Held | None:
        """A held run released to filing without its verification (it will not come); None if not held."""
        with self._lock:
            return self._release(key) if key in self._held else None

    def _release(self, key: RunKey) -> Held:
        held = self._held[key]
        self._move(key, RunState.FILING)
        self._filing[key] = Filing(dict(held.units))
        return held

    def file(self, key: RunKey, units: dict[str, UnitReport], serials: set[str]) -> None:
        """The run's records are with the delivery: it waits for an acknowledgement of each of ``serials``."""
        with self._lock:
            if self._state(key) is not RunState.FILING:  # a released run is filing already
                self._move(key, RunState.FILING)
            self._filing[key] = Filing(units, set(serials))

    def ack(self, key: RunKey, serial: str, update: Callable[[UnitReport], UnitReport]) -> bool:
        """The results service's word on one unit, applied to its report by ``update``; False if the run is not
        waiting for it (acknowledged already, or another solver's)."""
        with self._lock:
            filing = self._filing.get(key)
            if filing is None or serial not in filing.pending:
                return False
            filing.units[serial] = update(filing.units[serial])
            filing.pending.discard(serial)
            return True

    def finish(self, key: RunKey) -> list[UnitReport] | None:
        """The units of a run every unit of which is acknowledged, taken out of filing (its final report is
        the caller's to make and ``final``); None while some are not."""
        with self._lock:
            filing = self._filing.get(key)
            if filing is None or filing.pending:
                return None
            del self._filing[key]
            return list(filing.units.values())

    def final(self, report: RunReport) -> None:
        """The run's final report, kept to send again."""
        key = (report.station, report.run_id)
        with self._lock:
            self._move(key, RunState.FINAL)
            self._finals[key] = report
            self._finals.move_to_end(key)
            while len(self._finals) > self._finals_kept:
                self._finals.popitem(last=False)
