"""Messages between the solver and the results service, the solver's run reports, and what a station says
about the runs it retains for re-delivery."""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Iterable
from typing import Literal

from shared.frozen import Frozen
from shared.records import CalibrationRecord, Verdict


class StoreRequest(Frozen):
    """One unit's record and the report's dataset files (name -> CSV text)."""

    record: CalibrationRecord
    files: dict[str, str]


class StoreAck(Frozen):
    unit_serial: str
    run_id: str
    #: ``stored``: written now; ``duplicate``: this run was stored before (not written twice);
    #: ``rejected``: the request is invalid and retrying will not help (see ``reason``).
    status: Literal["stored", "duplicate", "rejected"]
    path: str = ""
    reason: str = ""


#: What became of one unit: ``pending`` (its record is handed to the results service, not yet acknowledged),
#: ``filed`` (acknowledged ``stored`` or ``duplicate``), ``rejected`` (the results service refused it, see
#: ``reasons``), ``failed`` (no record could be made for it, see ``reasons``).
UnitStatus = Literal["pending", "filed", "rejected", "failed"]


class SensorParameters(Frozen):
    """One sensor's eq. 1 parameters as a unit stores them: ``c = K u - b``."""

    gain: list[list[float]]  # K, 3x3 (a diagonal model's gains on the diagonal)
    bias: list[float]  # b, output units
    output_unit: str


class UnitParameters(Frozen):
    """What a writer stores in a unit: the three sensors' parameters."""

    accel: SensorParameters
    mag: SensorParameters
    gyro: SensorParameters


class UnitReport(Frozen):
    unit_serial: str
    slot: int
    verdict: Verdict
    accel_gain: list[float | None] | None = None
    gyro_gain: list[float | None] | None = None
    mag_gain: list[float | None] | None = None
    accel_rms: float | None = None
    mag_rms: float | None = None
    reasons: list[str] = []
    #: Names of the checks that failed, as ``sensor.check`` (e.g. ``gyro.rotation_angle_x``).
    failed_checks: list[str] = []
    status: UnitStatus = "pending"
    #: The results service's acknowledgement (``stored``, ``duplicate``, ``rejected``); None before it.
    ack: Literal["stored", "duplicate", "rejected"] | None = None
    #: In the ``fitted`` report of a run with a verification phase: the parameters for the station to write
    #: into the unit (only for a unit whose fit passed, or is unrated, with all three sensors).
    parameters: UnitParameters | None = None


class RunReport(Frozen):
    """Published by the solver for every run it owns. ``fitted`` is intermediate: the records are handed to
    the results service. The final word is ``filed`` (every unit acknowledged stored or duplicate) or
    ``failed`` (the run could not be fitted, or a unit failed or was rejected: ``reason`` and each unit's
    ``status`` say which). A station keeps a run's messages until its final report."""

    station: str
    run_id: str
    status: Literal["fitted", "filed", "failed"]
    reason: str = ""
    units: list[UnitReport] = []
    serials: list[str] = []
    #: The solver that made the report (its ``worker`` id).
    worker: str = ""
    #: ``failed`` because the station itself aborted the run (its reason in ``reason``), not for lost data.
    aborted: bool = False

    @property
    def final(self) -> bool:
        return self.status != "fitted"


#: What a station says it does with a retained run (``RetainedRun.state``):
#:
#: - ``""``: nothing to add: its routine is running, or it has ended (``complete``);
#: - ``"verifying"``: the routine is done and the station holds the run's verification phase: it waits for the
#:   solver's ``fitted`` report, or writes and verifies the units. A solver holding the run's records for that
#:   verification keeps them, and sends its ``fitted`` report again if it sent one (a station started again
#:   during the wait has not heard it);
#: - ``"abandoned"``: the station no longer holds the run: it was started again during the run and gave it up
#:   (``reason`` says why). Its end is published and retained: a ``run_aborted`` for a run stopped during its
#:   routine, a ``run_verified`` naming the reason in every slot for one stopped in its verification, whose
#:   units a solver can file as not verified at once instead of waiting for its ``verify_timeout_s``.
#:
#: A listing of a station from before these fields has neither (the defaults), and a station leaves both out
#: where they are the defaults, so a solver from before them reads its listing as long as no run is verifying
#: or abandoned.
RetainedState = Literal["", "verifying", "abandoned"]


class RetainedRun(Frozen):
    run_id: str
    #: The station published the run's end (``run_completed``, ``run_aborted`` or ``run_verified``): nothing
    #: more will come.
    complete: bool
    messages: int
    size_bytes: int
    state: RetainedState = ""
    #: Why the station gave the run up (``state`` ``abandoned``); "" otherwise.
    reason: str = ""


def _spans(numbers: Iterable[int]) -> list[tuple[int, int]]:
    """Sorted numbers as [first, end) spans: 0 1 2 5 6 -> (0, 3), (5, 7)."""
    out: list[tuple[int, int]] = []
    for n in sorted(set(numbers)):
        if out and out[-1][1] == n:
            out[-1] = (out[-1][0], n + 1)
        else:
            out.append((n, n + 1))
    return out


class RunSelection(Frozen):
    """A solver's query payload on ``station/<sid>/runs/<run id>``: the part of a retained run it lacks. The
    station replays every event of the run but the segments in ``held_segments``, and every sample block
    not in ``held_blocks`` (none with ``events_only``). A query without a payload, or a station older than
    this message, replays the whole run: the solver takes from it what it lacks."""

    held_segments: list[int] = []
    #: Per slot, the block numbers held, as [first, end) spans.
    held_blocks: dict[int, list[tuple[int, int]]] = {}
    events_only: bool = False

    @classmethod
    def holding(cls, segments: Iterable[int], blocks: dict[int, Iterable[int]]) -> RunSelection:
        """What a solver holding these segments and (per slot) these block numbers lacks."""
        return cls(held_segments=sorted(set(segments)), held_blocks={s: _spans(b) for s, b in blocks.items()})

    def wants_segment(self, index: int) -> bool:
        return index not in self.held_segments

    def wants_block(self, slot: int, block: int) -> bool:
        if self.events_only:
            return False
        spans = self.held_blocks.get(slot, [])
        i = bisect_right(spans, (block, 2**63)) - 1
        return not (i >= 0 and spans[i][0] <= block < spans[i][1])


class RetainedRuns(Frozen):
    """A station's answer on ``station/<sid>/runs``: the runs it keeps until their final report, oldest first.
    A station started again answers for the runs it kept on disk (``[retention] dir``) as well."""

    station: str
    runs: list[RetainedRun] = []


class RunsInProgress(Frozen):
    """The attachment of a station's reply on ``station/<sid>/runs``: which of the runs it lists it still
    makes (its routine or its verification runs now, in this process); a listed run not among them it will
    not go on with (it restarted, and kept the run from before). Beside the listing, not in it, so that a
    solver older than this reads the listing as before; a reply without it is from a station that does not
    say."""

    running: list[str] = []


class RetentionNotice(Frozen):
    """Published on ``station/<sid>/retention`` when the station drops a run it kept: nobody can fetch it
    again, so a solver that has not filed it cannot any more."""

    station: str
    dropped_run_id: str
    reason: str
    retained: list[str] = []
