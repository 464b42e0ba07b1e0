"""The station agent: runs the routine on its gimbal for the units in its slots and publishes it all.

A run publishes ``RunStarted``, the segments of every step (``stations.capture``), then ``RunCompleted``
with the number of sample blocks per slot, and, with the routine's ``[verify]``, the verification phase
(``stations.verification``). Any device error aborts the run with ``RunAborted`` and its reason; a run is
never reported complete unless every segment was measured.

The agent composes its parts, each one concept: device supervision (``stations.supervision``: open, reopen,
back off, give up), motion (``stations.motion``: moves, settling, following to rest), segment capture and the
verification phase, sharing the run in progress (``stations.run_context``). A stop (``shutdown``) ends every
wait at once, the start-of-run wait for the first samples included.

A run may leave slots empty: only the slots given a unit take part in it; the others keep streaming,
unpublished.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from datetime import UTC, datetime

from shared.errors import DeviceError, LinecalError
from shared.logtext import LOGGED_REASON, printable
from shared.product import load_product
from shared.version import __version__
from shared.wire.messages import Pose, RunAborted, RunCompleted, RunStarted, SlotInfo, StationCounts
from stations.capture import SegmentCapture
from stations.clock import Clock
from stations.config import StationConfig
from stations.gimbal import Gimbal
from stations.gimbal_state import StateReporter
from stations.imu.base import ImuSource
from stations.link import StationLink
from stations.maestro.driver import ServoController
from stations.motion import Motion
from stations.routine import GridStep, PosesStep, Routine
from stations.run_context import RunContext
from stations.supervision import (
    FIRST_SAMPLE_MIN_REAL_S,
    FIRST_SAMPLE_WAIT_S,
    DeviceSupervisor,
    ImuFactory,
    ServoFactory,
)
from stations.verification import Verification, utc_now

log = logging.getLogger("linecal.station")


def new_run_id(station: str) -> str:
    """A fresh run id: the station, the UTC time and a random suffix (unique on the line)."""
    return f"{station}-{datetime.now(UTC):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:6]}"


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    completed: bool
    reason: str = ""


class StationAgent:
    """``reopen_imu`` and ``reopen_servos`` open a device again after it failed (the runner that builds the
    agent gives the ones that open it from the configuration, as at start-up)."""

    def __init__(self, config: StationConfig, servos: ServoController, imus: dict[int, ImuSource],
                 link: StationLink, clock: Clock, routine: Routine | None = None, *,
                 reopen_imu: ImuFactory, reopen_servos: ServoFactory) -> None:
        self.config = config
        self.clock = clock
        self.link = link
        self.routine = routine or config.routine()
        self.product = load_product(config.product_file) if config.product_file is not None else None
        self.ctx = RunContext(clock)
        self.gimbal = Gimbal(config.gimbal, servos, clock)
        self.devices = DeviceSupervisor(config, servos, imus, link.samples, self.ctx, reopen_imu, reopen_servos,
                                        on_servos=self._servos_reopened)
        self.state = StateReporter(config, self.routine, self.ctx, link.state, lambda: self.devices.degraded,
                                   self._counts)
        self.devices.publish_health = self.state.publish_health
        self.motion = Motion(config, self.routine, self.product, self.gimbal, self.ctx, self.state, self.devices)
        self.capture = SegmentCapture(config, self.ctx, self.motion, self.devices, link)
        self.verification = Verification(lambda: self.product, self.ctx, self.motion, self.capture, self.devices,
                                         link, self.state)
        self.readers = self.devices.readers
        #: Guards the run id and the abort flag, so an abort for a run about to begin is not lost.
        self._run_lock = threading.Lock()
        #: Aborts asked for runs that had not begun yet: run id -> reason (the run aborts as it begins).
        self._cancelled: dict[str, str] = {}
        #: Held by a run and by a manual move (jog, Go Home): one user of the servos at a time.
        self._motion = threading.Lock()
        self.devices.start()

    def _counts(self) -> StationCounts:
        """The station's counters as its state carries them."""
        counts = StationCounts(reopens=self.devices.reopens, reopens_failed=self.devices.reopens_failed)
        retention = getattr(self.link, "retention", None)  # a recording link (tests, benchmarks) retains nothing
        if retention is None:
            return counts
        return counts.model_copy(update={"retention_runs": len(retention.run_ids()),
                                         "retention_bytes": retention.size_bytes,
                                         "retention_dropped": retention.counters["runs_dropped"]})

    def _servos_reopened(self, servos: ServoController) -> None:
        self.gimbal.servos = servos

    # -- what the station is doing ----------------------------------------------------------------------
    @property
    def servos(self) -> ServoController:
        return self.devices.servos

    @property
    def _run_id(self) -> str | None:
        return self.ctx.run_id

    @property
    def run_id(self) -> str | None:
        """The id of the run in progress, or None when the station is idle."""
        return self.ctx.run_id

    @property
    def healthy(self) -> bool:
        return self.devices.healthy

    @property
    def degraded_reason(self) -> str:
        """Why the station is degraded (a device down and being reopened), or "" while every device works."""
        return self.devices.degraded if not self.devices.healthy else ""

    @property
    def maestro_down(self) -> str | None:
        """Why the Maestro is down, or None while it works."""
        return self.devices.servos_down

    @property
    def lost(self) -> threading.Event:
        """Set when the agent gave up reopening a device (``lost_reason`` says which and why)."""
        return self.devices.lost

    @property
    def lost_reason(self) -> str:
        return self.devices.lost_reason

    @property
    def on_lost(self) -> Callable[[], None] | None:
        """Called (from the supervision thread) when the agent gives up."""
        return self.devices.on_lost

    @on_lost.setter
    def on_lost(self, hook: Callable[[], None] | None) -> None:
        self.devices.on_lost = hook

    def expected_move_s(self, gimbal_axis: str, span_deg: float, speed: int | None = None) -> float | None:
        return self.motion.expected_move_s(gimbal_axis, span_deg, speed)

    # -- control ----------------------------------------------------------------------------------------
    def abort(self, reason: str, run_id: str | None = None) -> None:
        """Stop the current run at once (operator). With ``run_id``: only that run, also if it has not begun
        yet (it then aborts as it begins, with ``reason``)."""
        with self._run_lock:
            if run_id is not None and run_id != self.ctx.run_id:
                self._cancelled[run_id] = reason
                return
            self.ctx.abort(reason)

    def shutdown(self, reason: str) -> None:
        """Stop for good (a stop signal): the run in progress, a wait for a device or the solver and the
        reopen backoff all end at once; no run starts after this."""
        self.ctx.stop_reason = reason
        self.ctx.closing.set()
        self.devices.wake()
        self.abort(reason)

    def publish_idle(self) -> None:
        """Publish the idle state (no run, not moving), e.g. when the station starts taking commands."""
        self.state.publish_still("degraded" if self.degraded_reason else "idle")

    def manual_move(self, pose: Pose | None) -> Pose:
        """Move the idle gimbal to ``pose`` (a jog), or send Go Home when ``pose`` is None, publishing its
        state while it moves; the reached pose. Refused (``LinecalError``) while a run is in progress or the
        Maestro is down; a stop of the station ends the wait."""
        with self._motion:
            if self.ctx.run_id is not None:
                raise LinecalError(f"run {self.ctx.run_id} is in progress on station {self.config.station}; jog "
                                   "and Go Home only when it is idle (abort the run first)")
            if self.devices.servos_down is not None:
                raise DeviceError(f"the Maestro of station {self.config.station} is down "
                                  f"({self.devices.servos_down}); it is being opened again, try once it is back")
            return self.motion.manual(pose)

    def _wait_for_solver(self) -> None:
        waited = 0.0
        while not self.link.solver_present():
            if waited == 0.0 or waited >= 10.0:
                log.warning("no solver on the bus of line %s: waiting before starting the run (start the solver "
                            "service, or check the station's line name and router)", self.config.line)
                waited = 0.0
            if self.ctx.aborted.wait(1.0) or self.ctx.closing.is_set():
                self.ctx.check()
            waited += 1.0

    # -- run --------------------------------------------------------------------------------------------
    def run(self, serials: dict[int, str], run_id: str | None = None) -> RunOutcome:
        """Run the routine once for the units in ``serials`` (slot -> unit serial); slots not in it are empty
        and take no part in the run. ``run_id``: the id given out when the batch was accepted (a command's
        reply), else a new one. A manual move in progress finishes first."""
        with self._motion:
            return self._run(serials, run_id or new_run_id(self.config.station))

    def _begin(self, serials: dict[int, str], run_id: str) -> None:
        cfg, ctx = self.config, self.ctx
        unknown = sorted(set(serials) - set(self.readers))
        if unknown or not serials:
            raise LinecalError(f"no unit serial for any slot of station {cfg.station}; give at least one" if not serials
                               else f"slot(s) {unknown} are not slots of station {cfg.station} (its slots: "
                               f"{sorted(self.readers)})")
        ctx.segments_done = 0
        ctx.verified_done = 0
        with self._run_lock:
            ctx.run_id = run_id
            ctx.aborted.clear()
            ctx.abort_reason = ""
            if (why := self._cancelled.pop(run_id, None)) is not None:  # aborted before it began
                ctx.abort(why)
        ctx.active = {slot: self.readers[slot] for slot in sorted(serials)}
        ctx.still_gyro = {}

    def _await_first_samples(self, run_id: str) -> None:
        wait_s = max(self.clock.real_seconds(FIRST_SAMPLE_WAIT_S), FIRST_SAMPLE_MIN_REAL_S)
        deadline = time.monotonic() + wait_s
        if silent := [slot for slot, r in self.ctx.active.items() if not r.seen_sample]:
            log.info("run %s waits up to %.3g s for the first samples of slot(s) %s", run_id, wait_s,
                     ", ".join(map(str, silent)))
        for slot, r in self.ctx.active.items():
            # a stop (SIGTERM) or an abort ends the wait at once, as a failed device does
            if not r.wait_first_sample(deadline - time.monotonic(), self.ctx.aborted):
                self.ctx.check()
                reason = f"IMU slot {slot} sends no samples; check its port and that it streams"
                r.fail(reason)
                raise DeviceError(reason)

    def _started(self, serials: dict[int, str], run_id: str) -> RunStarted:
        cfg = self.config
        return RunStarted(
            station=cfg.station, line=cfg.line, run_id=run_id, started_at=utc_now(),
            routine_name=self.routine.name, routine_hash=self.routine.digest(),
            routine=self.routine.model_dump(mode="json"), software_version=__version__,
            slots=[SlotInfo(slot=s.slot, unit_serial=serials[s.slot], rate_hz=self.readers[s.slot].source.rate_hz,
                            accel_range=s.accel_range, gyro_range=s.gyro_range, mag_range=s.mag_range,
                            counter=s.adapter.has_counter)
                   for s in cfg.slots if s.slot in serials],
            segments_expected=self.routine.segments_expected(), mounting_deg=cfg.gimbal.mounting_deg,
            product=self.product.model_dump(mode="json") if self.product is not None else None,
            t_s=self.clock.now(),
        )

    def _run(self, serials: dict[int, str], run_id: str) -> RunOutcome:
        self._begin(serials, run_id)
        ctx = self.ctx
        try:
            # a viewer sees the run at once, also while it waits for its devices or a solver
            self.state.publish_still("starting")
            ctx.check()
            self.devices.wait_devices(sorted(serials))
            self._wait_for_solver()
            self._await_first_samples(run_id)
            try:
                self.gimbal.configure()
            except DeviceError as exc:
                ctx.check()
                self.devices.servos_failed(str(exc))
                raise
            self.verification.raw_output(serials)
            for slot, r in ctx.active.items():
                r.begin_run(run_id, serials[slot])
            self.link.event(self._started(serials, run_id))
            log.info("run %s started: units %s", run_id, ", ".join(serials[s] for s in sorted(serials)))
            for i, step in enumerate(self.routine.steps):
                ctx.step = i
                if isinstance(step, GridStep | PosesStep):
                    self.capture.grid(run_id, step)
                else:
                    self.capture.rotation(run_id, step)
            blocks = {slot: r.end_run() for slot, r in ctx.active.items()}
            verify = self.routine.verify
            self.link.event(RunCompleted(run_id=run_id, ended_at=utc_now(), segments=ctx.segments_done,
                                         blocks=blocks, t_s=self.clock.now()), ends_run=verify is None)
            log.info("run %s completed: %d segments", run_id, ctx.segments_done)
            unverified = self.verification.run(run_id, serials, verify) if verify is not None else ""
            self.state.publish(Pose(), Pose(), False, "done", force=True)
            return RunOutcome(run_id, True, unverified)
        except LinecalError as exc:
            for r in self.readers.values():
                r.end_run(publish=False)  # the run is void: its last samples are not needed
            reason = str(exc)
            log.error("run %s aborted: %s", run_id, printable(reason, LOGGED_REASON))
            try:
                self.link.event(RunAborted(run_id=run_id, ended_at=utc_now(), reason=reason))
            except LinecalError as bus_exc:  # the bus itself is gone: the solver sees the token vanish
                log.error("could not report the abort: %s", bus_exc)
            self.motion.follow_to_rest()
            return RunOutcome(run_id, False, reason)
        finally:
            self._end()

    def resume_verification(self, serials: dict[int, str], run_id: str) -> RunOutcome:
        """Take up the verification phase of run ``run_id``, which the station was stopped in (its routine was
        done), for its units ``serials``, still in their slots: wait for the fit (kept with the run, or sent
        again by the solver), write and verify as the run would have. Whatever keeps it from starting (a device
        down, the routine without its ``[verify]``) is said in the run's ``RunVerified``, as a phase cut short."""
        verify = self.routine.verify
        with self._motion:
            try:
                self._begin(serials, run_id)
                self.state.publish_still("resuming the verification")
                self.ctx.check()
                if verify is None:
                    raise LinecalError(f"the routine of station {self.config.station} has no [verify] any more")
                self.devices.wait_devices(sorted(serials))
                self._await_first_samples(run_id)
                try:
                    self.gimbal.configure()
                except DeviceError as exc:
                    self.ctx.check()
                    self.devices.servos_failed(str(exc))
                    raise
            except LinecalError as exc:
                reason = f"the verification could not be taken up again after the station's restart: {exc}"
                log.error("run %s: %s", run_id, reason)
                self.verification.unverified(run_id, serials, reason)
                self._end()
                return RunOutcome(run_id, True, reason)
            log.info("run %s: verification taken up again after the station's restart: units %s", run_id,
                     ", ".join(serials[s] for s in sorted(serials)))
            try:
                unverified = self.verification.run(run_id, serials, verify)
                self.state.publish(Pose(), Pose(), False, "done", force=True)
            finally:
                self._end()
            return RunOutcome(run_id, True, unverified)

    def _end(self) -> None:
        """The station is idle again after a run."""
        with self._run_lock:
            self.ctx.run_id = None
        self.ctx.active = {}
        with suppress(LinecalError):  # a viewer sees the station idle again (the bus may be gone)
            self.publish_idle()

    def close(self) -> None:
        self.ctx.closing.set()
        self.devices.close()
        self.link.close()
