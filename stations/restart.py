"""A station started again: what becomes of the runs it was stopped in the middle of.

With its runs on disk (``[retention] dir``), a station that was killed or lost power finds the runs that had
not ended (``RunRetention.interrupted``) and, before it takes a batch, says what becomes of each, on the bus
and in its log, so that no solver waits on a run nobody holds:

- stopped during its routine: the routine cannot go on where it stopped, so the run ends aborted
  (``run_aborted`` with the reason); its units are run again;
- stopped after its routine, in its verification (waiting for the fit, or writing and verifying): taken up
  again when the station's first batch, known as it starts (``--serial``, a simulated station's own units, or
  the batch file already in place), names the run's units in the same slots, so they are still there; that
  batch is then the run's verification. Otherwise the verification is given up: a ``run_verified`` names the
  reason in every slot, and the solver files the units as not verified.

A run ended or given up here is ``abandoned`` in the station's listing (``RetainedRun.state``) with the
reason; one taken up again is ``verifying`` until its ``run_verified``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from pydantic import ValidationError

from shared.errors import LinecalError
from shared.wire.messages import EVENT, RunAborted, RunStarted
from stations.retention import Interrupted
from stations.runner import Station
from stations.verification import utc_now

log = logging.getLogger("linecal.station")


@dataclass(frozen=True)
class Unfinished:
    """A run the station was stopped in: its id, its start (None if that is not retained) and whether its
    routine was done (its verification followed)."""

    run_id: str
    started: RunStarted | None
    verifying: bool

    @property
    def serials(self) -> dict[int, str]:
        """The run's units, slot -> serial."""
        return {s.slot: s.unit_serial for s in self.started.slots} if self.started is not None else {}


def unfinished(run: Interrupted) -> Unfinished:
    started = None
    for kind, payload in run.messages:
        if kind == "events":
            try:
                event = EVENT.validate_json(payload)
            except ValidationError:
                continue
            if isinstance(event, RunStarted):
                started = event
            break  # a run starts with its RunStarted, or that is not retained
    return Unfinished(run.run_id, started, run.verifying)


def shown(serials: dict[int, str]) -> str:
    return " ".join(f"{slot}={serials[slot]}" for slot in sorted(serials)) or "no unit"


class Restart:
    """The runs of ``station`` that a stop interrupted, found as it starts."""

    def __init__(self, station: Station) -> None:
        self.station = station
        self.runs = [unfinished(r) for r in station.agent.link.retention.interrupted()]

    @property
    def verifications(self) -> list[Unfinished]:
        """The runs stopped in their verification, oldest first."""
        return [r for r in self.runs if r.verifying]

    def end_routines(self) -> None:
        """Every run stopped during its routine ends aborted, the reason published and logged."""
        link = self.station.agent.link
        for run in self.runs:
            if run.verifying:
                continue
            reason = ("the station was started again during the run's routine (it was killed or lost power before "
                      "the routine's end), so the routine cannot go on: the run is void, run its units again")
            link.retention.abandon(run.run_id, reason)
            log.error("run %s aborted: %s", run.run_id, reason)
            try:
                link.event(RunAborted(run_id=run.run_id, ended_at=utc_now(), reason=reason))
            except LinecalError as exc:  # retained all the same: a solver fetches it
                log.error("could not publish the abort of run %s: %s", run.run_id, exc)

    def settle(self, batch: dict[int, str] | None, source: str) -> Unfinished | None:
        """The run whose verification is taken up again: the latest one stopped in its verification whose
        units ``batch`` (the first batch, known as the station starts; None: none is) names in their slots.
        Every other one is given up, saying why; ``source`` says where the batch came from."""
        agent = self.station.agent
        routine = agent.routine
        resumed: Unfinished | None = None
        for run in reversed(self.verifications):
            if run.started is None:
                why = "its start is not in the station's retention, so its units are not known"
            elif run.started.routine_hash != routine.digest():
                why = (f"the station's routine is not the run's any more (digest {run.started.routine_hash[:12]} "
                       f"then, {routine.digest()[:12]} now)")
            elif routine.verify is None:
                why = "the station's routine has no [verify] any more"
            elif batch is None:
                why = (f"no batch known as it started says the units are still in their slots ({source}); to take "
                       "a verification up again, start the station with the run's units as its first batch")
            elif resumed is not None:
                why = f"the units of run {resumed.run_id}, later, are the ones in the slots"
            elif batch != run.serials:
                why = (f"its first batch ({source}: {shown(batch)}) is not the run's units in their slots "
                       f"({shown(run.serials)})")
            else:
                resumed = run
                log.info("run %s: the station was started again during its verification; its units are still in "
                         "their slots (%s: %s), so the verification is taken up again", run.run_id, source,
                         shown(batch))
                continue
            self.give_up(run, why)
        return resumed

    def give_up(self, run: Unfinished, why: str) -> None:
        reason = (f"the station was started again during the run's verification, and {why}: the units were not "
                  "verified; test them again")
        agent = self.station.agent
        agent.link.retention.abandon(run.run_id, reason)
        log.error("run %s: verification given up: %s", run.run_id, reason)
        agent.verification.unverified(run.run_id, run.serials, reason)
