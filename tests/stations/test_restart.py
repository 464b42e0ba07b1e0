"""What a station started again does with the runs its retention on disk says it was stopped in: one stopped
during its routine ends aborted; one stopped in its verification is taken up again when the first batch
names its units in their slots, and given up otherwise, the reason said. The station here is its retention
on disk, its routine and a recorder of what it publishes (``test_restart_process`` runs the real command)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from shared.wire.messages import RunAborted, RunCompleted, RunStarted, SlotInfo
from stations.restart import Restart
from stations.retention import RetentionConfig, RunRetention
from stations.routine import Routine, default_routine

ROUTINE = default_routine()
UNITS = {0: "U-0", 1: "U-1"}


@dataclass
class _Link:
    retention: RunRetention
    events: list[object] = field(default_factory=list)

    def event(self, event: RunAborted, ends_run: bool = True) -> None:
        self.retention.add(event.run_id, "events", event.model_dump_json().encode(), ends_run=ends_run)
        self.events.append(event)


@dataclass
class _Verification:
    given_up: list[tuple[str, dict[int, str], str]] = field(default_factory=list)

    def unverified(self, run_id: str, serials: dict[int, str], reason: str) -> None:
        self.given_up.append((run_id, serials, reason))


@dataclass
class _Agent:
    link: _Link
    routine: Routine = ROUTINE
    verification: _Verification = field(default_factory=_Verification)


@dataclass
class _Station:
    agent: _Agent


def _started(run_id: str, routine: Routine = ROUTINE, units: dict[int, str] = UNITS) -> bytes:
    return RunStarted(station="st1", line="l", run_id=run_id, started_at="2026-01-01T00:00:00Z",
                      routine_name=routine.name, routine_hash=routine.digest(), routine=routine.model_dump(mode="json"),
                      software_version="test", segments_expected=routine.segments_expected(),
                      slots=[SlotInfo(slot=s, unit_serial=u, rate_hz=256.0) for s, u in units.items()]
                      ).model_dump_json().encode()


def _completed(run_id: str) -> bytes:
    return RunCompleted(run_id=run_id, ended_at="2026-01-01T00:01:37Z", segments=48, blocks={0: 3, 1: 3}
                        ).model_dump_json().encode()


def _killed_in(tmp_path: Path, runs: dict[str, str], routine: Routine = ROUTINE) -> _Station:
    """A station started again after a kill, in the runs ``run id -> "routine" or "verification"``."""
    config = RetentionConfig(dir=tmp_path / "retention")
    before = RunRetention(config, station="st1")
    for run_id, where in runs.items():
        before.add(run_id, "events", _started(run_id, routine))
        before.add(run_id, "samples", b"a block")
        if where == "verification":
            before.add(run_id, "events", _completed(run_id), verify_next=True)
    before.close()
    return _Station(_Agent(_Link(RunRetention(config, station="st1"))))


def _state(station: _Station, run_id: str) -> tuple[str, bool]:
    run = next(r for r in station.agent.link.retention.listing() if r.run_id == run_id)
    return run.state, run.complete


def test_a_run_stopped_during_its_routine_ends_aborted_saying_why(tmp_path: Path,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    station = _killed_in(tmp_path, {"r1": "routine"})
    restart = Restart(station)  # type: ignore[arg-type]
    assert restart.verifications == []
    restart.end_routines()
    [aborted] = station.agent.link.events
    assert isinstance(aborted, RunAborted) and aborted.run_id == "r1"
    assert "started again during the run's routine" in aborted.reason and "run its units again" in aborted.reason
    assert _state(station, "r1") == ("abandoned", True)
    assert "run r1 aborted: the station was started again" in caplog.text


def test_a_verification_is_taken_up_again_when_the_first_batch_names_the_units_in_their_slots(
        tmp_path: Path) -> None:
    station = _killed_in(tmp_path, {"r1": "verification"})
    restart = Restart(station)  # type: ignore[arg-type]
    assert _state(station, "r1") == ("verifying", False)  # what a solver that asks hears meanwhile
    resumed = restart.settle(dict(UNITS), "--serial")
    assert resumed is not None and resumed.run_id == "r1" and resumed.serials == UNITS
    assert station.agent.verification.given_up == [] and _state(station, "r1") == ("verifying", False)


@pytest.mark.parametrize(("batch", "source", "why"), [
    (None, "its batches come from start commands on the bus", "no batch known as it started says the units are "
     "still in their slots (its batches come from start commands on the bus)"),
    ({0: "U-0", 1: "OTHER"}, "--serial", "its first batch (--serial: 0=U-0 1=OTHER) is not the run's units in their "
     "slots (0=U-0 1=U-1)"),
    ({0: "U-0"}, "the batch file next-batch", "is not the run's units in their slots"),
])
def test_a_verification_the_first_batch_does_not_vouch_for_is_given_up_saying_why(
        tmp_path: Path, batch: dict[int, str] | None, source: str, why: str) -> None:
    station = _killed_in(tmp_path, {"r1": "verification"})
    assert Restart(station).settle(batch, source) is None  # type: ignore[arg-type]
    [(run_id, serials, reason)] = station.agent.verification.given_up
    assert run_id == "r1" and serials == UNITS and why in reason, reason
    assert reason.startswith("the station was started again during the run's verification, and ")
    assert reason.endswith("the units were not verified; test them again")
    assert _state(station, "r1")[0] == "abandoned"


def test_a_verification_of_another_routine_is_given_up(tmp_path: Path) -> None:
    station = _killed_in(tmp_path, {"r1": "verification"}, routine=default_routine(verify=False))
    assert Restart(station).settle(dict(UNITS), "--serial") is None  # type: ignore[arg-type]
    [(_, _, reason)] = station.agent.verification.given_up
    assert "the station's routine is not the run's any more (digest" in reason


def test_of_two_verifications_on_the_same_units_the_later_is_taken_up(tmp_path: Path) -> None:
    station = _killed_in(tmp_path, {"r1": "verification", "r2": "verification", "r3": "routine"})
    restart = Restart(station)  # type: ignore[arg-type]
    restart.end_routines()
    resumed = restart.settle(dict(UNITS), "--serial")
    assert resumed is not None and resumed.run_id == "r2"
    [(run_id, _, reason)] = station.agent.verification.given_up
    assert run_id == "r1" and "the units of run r2, later, are the ones in the slots" in reason
    assert [e.run_id for e in station.agent.link.events] == ["r3"]  # type: ignore[attr-defined]
