"""The run ledger on its own, no bus: every move of a run's life (held -> filing -> final), the verifications
that come early, late or for a run that is not this solver's, and the moves a run cannot make."""

from __future__ import annotations

from typing import Any

import pytest

from services.solver.ledger import TRANSITIONS, Held, LedgerError, RunLedger, RunState, VerifyTurn
from shared.records import Verdict
from shared.wire.messages import RunVerified
from shared.wire.results import RunReport, UnitReport

KEY = ("st1", "st1-run-1")


def _units(*serials: str) -> dict[str, UnitReport]:
    return {s: UnitReport(unit_serial=s, slot=i, verdict=Verdict.PASS) for i, s in enumerate(serials)}


def _held(fitted_at: float = 0.0, *serials: str) -> Held:
    run: Any = object()  # the ledger keeps the run, it never looks into it
    return Held(run, None, _units(*(serials or ("A",))), [], fitted_at)


def _verified(run_id: str = KEY[1]) -> RunVerified:
    return RunVerified(run_id=run_id, ended_at="2026-01-01T00:00:00+00:00", slots=[])


def _filed(units: list[UnitReport]) -> RunReport:
    return RunReport(station=KEY[0], run_id=KEY[1], status="filed", units=units)


def test_a_run_without_verification_goes_from_filing_to_final_once_every_unit_is_acknowledged() -> None:
    ledger = RunLedger()
    assert ledger.state(KEY) is None
    ledger.file(KEY, _units("A", "B"), {"A", "B"})
    assert ledger.state(KEY) is RunState.FILING and ledger.filing_runs() == [KEY[1]]
    assert ledger.ack(KEY, "A", lambda u: u.model_copy(update={"status": "filed"}))
    assert ledger.finish(KEY) is None  # B is not acknowledged yet
    assert not ledger.ack(KEY, "A", lambda u: u)  # a second word on A changes nothing
    assert ledger.ack(KEY, "B", lambda u: u.model_copy(update={"status": "rejected"}))
    units = ledger.finish(KEY)
    assert units is not None and [u.status for u in units] == ["filed", "rejected"]
    assert ledger.finish(KEY) is None  # taken once
    ledger.final(_filed(units))
    assert ledger.state(KEY) is RunState.FINAL and ledger.final_report(KEY) is not None


def test_a_held_run_is_released_by_its_verification() -> None:
    ledger = RunLedger()
    assert ledger.hold(KEY, _held()) is None
    assert ledger.state(KEY) is RunState.HELD and ledger.held_runs() == [KEY[1]]
    turn, held = ledger.verified(KEY, _verified(), adoptable=True)
    assert turn is VerifyTurn.RELEASE and held is not None
    assert ledger.state(KEY) is RunState.FILING and ledger.held_runs() == []
    turn, _ = ledger.verified(KEY, _verified(), adoptable=True)  # the same verification again
    assert turn is VerifyTurn.IGNORED


def test_a_verification_before_the_run_is_held_waits_for_it() -> None:
    ledger = RunLedger()
    turn, held = ledger.verified(KEY, _verified(), adoptable=True)
    assert turn is VerifyTurn.EARLY and held is None and ledger.state(KEY) is None
    early = ledger.hold(KEY, _held())
    assert early is not None and early.run_id == KEY[1]
    assert ledger.hold(("st1", "other"), _held()) is None  # kept for its own run only


def test_a_verification_of_another_solvers_run_or_a_final_one_is_ignored() -> None:
    ledger = RunLedger()
    assert ledger.verified(KEY, _verified(), adoptable=False) == (VerifyTurn.IGNORED, None)
    ledger.final(_filed([]))
    assert ledger.verified(KEY, _verified(), adoptable=True) == (VerifyTurn.IGNORED, None)


def test_early_verifications_are_bounded() -> None:
    ledger = RunLedger(early_kept=2)
    for i in range(3):
        ledger.verified(("st1", f"r{i}"), _verified(f"r{i}"), adoptable=True)
    assert ledger.hold(("st1", "r0"), _held()) is None  # the oldest was forgotten
    assert ledger.hold(("st1", "r2"), _held()) is not None


def test_held_runs_expire_after_the_timeout_into_filing() -> None:
    ledger = RunLedger()
    ledger.hold(("st1", "old"), _held(10.0))
    ledger.hold(("st1", "new"), _held(100.0))
    expired = ledger.expire(now=105.0, timeout_s=60.0)
    assert [k for k, _ in expired] == [("st1", "old")]
    assert ledger.state(("st1", "old")) is RunState.FILING and ledger.state(("st1", "new")) is RunState.HELD
    assert ledger.expire(now=105.0, timeout_s=60.0) == []  # released once


def test_final_reports_are_bounded_and_a_final_run_may_be_filed_again() -> None:
    ledger = RunLedger(finals_kept=2)
    for i in range(3):
        ledger.final(RunReport(station="st1", run_id=f"r{i}", status="failed"))
    assert ledger.final_report(("st1", "r0")) is None and ledger.final_report(("st1", "r2")) is not None
    ledger.file(("st1", "r2"), _units("A"), {"A"})  # fetched again after a restart: filed again
    assert ledger.state(("st1", "r2")) is RunState.FILING


def test_moves_a_run_does_not_have_are_refused() -> None:
    ledger = RunLedger()
    ledger.hold(KEY, _held())
    with pytest.raises(LedgerError, match="cannot go from held to held"):
        ledger.hold(KEY, _held())
    with pytest.raises(LedgerError, match="cannot go from held to final"):
        ledger.final(_filed([]))
    assert RunState.FINAL not in TRANSITIONS[RunState.HELD]


def test_fetched_runs_are_remembered_bounded() -> None:
    ledger = RunLedger(finals_kept=1)
    ledger.note_fetched(("st1", "a"))
    ledger.note_fetched(("st1", "b"))
    assert not ledger.fetched(("st1", "a")) and ledger.fetched(("st1", "b"))
