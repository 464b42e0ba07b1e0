"""The station agent: runs the routine on its gimbal for the units in its slots and publishes it all.

A run publishes ``RunStarted``, one ``Segment`` per static pose and three per gyro rotation (still
before, rotation, still after), then ``RunCompleted`` with the number of sample blocks per slot. Any
device error aborts the run with ``RunAborted`` and its reason; a run is never reported complete
unless every segment was measured.

Each segment carries the station clock at its first and end marks and how long it was expected to last,
so the solver can check durations and sample rates. A static pose, and the still windows of a rotation,
must be still: the spread of each slot's raw gyro and accelerometer samples is checked against the
``[stillness]`` limits; a segment that moved is measured once more, and if it moves again the run is
aborted with the pose, the slot and the figures. After each move the agent waits the gimbal's settle
time, or, with the routine's ``[settle]`` table, until the gyro of every slot says the gimbal is still
(at most that long; ``_await_stillness``).

The agent supervises its devices. An IMU whose port fails (a read error, the port gone) or a Maestro that
fails during a run aborts the run in progress; the device is then closed and opened again from the
configuration (as at start-up), after a backoff that doubles from ``backoff_first_s`` to ``backoff_max_s``
(``[supervision]``), while the gimbal state says ``degraded`` with the reason. A run started while a device
is down waits for it. An attempt succeeds when the device works, not when its port opens: a Maestro must
answer, an IMU must deliver a sample within ``FIRST_SAMPLE_WAIT_S``. After ``reopen_attempts`` failed
attempts in a row the agent gives up (``lost``): the station command exits with its own code so that the
service manager starts it afresh. A stop (``shutdown``) ends every wait at once, the start-of-run wait for
the first samples included.

A run may leave slots empty: only the slots given a unit take part in it; the others keep streaming,
unpublished.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

import numpy as np

from shared.errors import ConfigError, DeviceError, LinecalError
from shared.product import Writer, load_product
from shared.version import __version__
from shared.wire.messages import (
    GimbalState,
    Pose,
    RunAborted,
    RunCompleted,
    RunStarted,
    RunVerified,
    Segment,
    SegmentKind,
    SlotInfo,
    SlotRange,
    SlotVerification,
    VerifyMean,
    VerifyPose,
)
from shared.wire.results import RunReport
from stations.clock import Clock
from stations.config import SlotConfig, StationConfig
from stations.gimbal import Gimbal
from stations.imu.base import ImuSource
from stations.imu.config import open_imu
from stations.maestro.driver import MaestroDriver, ServoController
from stations.publisher import StationPublisher
from stations.reader import SegmentStats, SlotReader
from stations.routine import GridStep, PosesStep, RotationStep, Routine, VerifyPhase, _axis_dps, rotation_sign
from stations.writer import SourcePort, raw_output, write_unit

log = logging.getLogger("linecal.station")

#: How long a device opened (at the start of a run, or again after it failed) has to deliver its first sample
#: (station clock seconds); a real IMU streams at once.
FIRST_SAMPLE_WAIT_S = 5.0
#: ... and at least this long in real time, as the reader threads need real time to pick the samples up.
FIRST_SAMPLE_MIN_REAL_S = 2.0
#: Step of the supervision's wait for those samples (station clock seconds): a virtual clock advances only
#: in sleeps, and simulated devices make samples only as it does.
_SAMPLE_WAIT_STEP_S = 0.05


class NotStillError(LinecalError):
    """A unit moved during a segment that must be still, in both measurements of it."""


def _utc() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _angles(pose: Pose) -> str:
    return f"pan {pose.pan_deg:g}, roll {pose.roll_deg:g}, tilt {pose.tilt_deg:g} deg"


@dataclass(frozen=True)
class _Mark:
    """A segment boundary: the station clock, each slot's next sequence number and the statistics of the
    samples since the mark before."""

    t_s: float
    seq: dict[int, int]
    stats: dict[int, SegmentStats]


def _mean_of(stats: SegmentStats) -> VerifyMean:
    return VerifyMean(count=stats.count, mean=[float(v) for v in stats.mean], sd=[float(v) for v in stats.sd])


def open_slot_imu(slot: SlotConfig) -> ImuSource:
    """The IMU of a slot, opened from its configuration (at start-up and when it is opened again)."""
    return open_imu(slot.port, slot.adapter)


def open_maestro(config: StationConfig) -> MaestroDriver:
    """The station's Maestro, opened from its configuration (at start-up and when it is opened again)."""
    m = config.maestro
    return MaestroDriver(m.port, device=m.device, baudrate=m.baudrate, timeout_s=m.timeout_s)


def new_run_id(station: str) -> str:
    """A fresh run id: the station, the UTC time and a random suffix (unique on the line)."""
    return f"{station}-{datetime.now(UTC):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:6]}"


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    completed: bool
    reason: str = ""


class StationAgent:
    """``reopen_imu`` and ``reopen_servos`` open a device again after it failed (by default from the
    configuration, as ``build_station`` does at start-up)."""

    def __init__(self, config: StationConfig, servos: ServoController, imus: dict[int, ImuSource],
                 publisher: StationPublisher, clock: Clock, routine: Routine | None = None, *,
                 reopen_imu: Callable[[SlotConfig], ImuSource] = open_slot_imu,
                 reopen_servos: Callable[[StationConfig], ServoController] = open_maestro) -> None:
        self.config = config
        self.clock = clock
        self.gimbal = Gimbal(config.gimbal, servos, clock)
        self.servos = servos
        self.publisher = publisher
        self.routine = routine or config.routine()
        self.product = load_product(config.product_file) if config.product_file is not None else None
        self._settle_sd_max_counts = self._settle_limit_counts()
        #: Per slot the raw gyro's mean over the run's last still segment (settle detection's reference).
        self._still_gyro: dict[int, np.ndarray] = {}
        self._abort = threading.Event()
        self._abort_reason = ""
        self._reopen_imu = reopen_imu
        self._reopen_servos = reopen_servos
        #: Why the Maestro is down (None while it works).
        self._servos_down: str | None = None
        self._healthy = threading.Event()  # every device works
        self._healthy.set()
        self._trouble = threading.Event()  # a device failed: the supervision thread looks
        self._closing = threading.Event()  # shutdown: ends every wait of the agent and its supervision
        self._stop_reason = ""
        #: Set when the agent gave up reopening a device (``lost_reason`` says which and why).
        self.lost = threading.Event()
        self.lost_reason = ""
        #: Called (from the supervision thread) when the agent gives up.
        self.on_lost: Callable[[], None] | None = None
        self._degraded_reason = ""
        self._active: dict[int, SlotReader] = {}
        self._last_target = Pose()
        self._last_reported = Pose()
        self._state_lock = threading.Lock()
        self.readers = {
            s.slot: SlotReader(config.station, s.slot, imus[s.slot], publisher.samples, clock, s.block_samples,
                               self._device_failed)
            for s in config.slots
        }
        self._segments_done = 0
        self._verified_done = 0  # verification poses measured in the run
        self._step = 0
        self._run_id: str | None = None
        #: Guards the run id and the abort flag, so an abort for a run about to begin is not lost.
        self._run_lock = threading.Lock()
        #: Aborts asked for runs that had not begun yet: run id -> reason (the run aborts as it begins).
        self._cancelled: dict[str, str] = {}
        #: Held by a run and by a manual move (jog, Go Home): one user of the servos at a time.
        self._motion = threading.Lock()
        self._last_state = 0.0
        for r in self.readers.values():
            r.start()
        self._supervisor = threading.Thread(target=self._supervise, name=f"supervision {config.station}",
                                            daemon=True)
        self._supervisor.start()

    def _settle_limit_counts(self) -> float | None:
        """The settle detection's limit on the raw gyro's sd, in counts (None: the fixed settle time)."""
        settle = self.routine.settle
        if settle is None:
            return None
        gain = settle.gyro_dps_per_count
        if gain is None and self.product is not None:
            gain = self.product.gyro.gain_nominal
        if gain is None:
            raise ConfigError(
                f"routine {self.routine.name!r} detects settling by the gyro in deg/s but station "
                f"{self.config.station} knows no gyro gain: give the station a product_file with a gyro "
                "gain_nominal, or gyro_dps_per_count in the routine's [settle] table")
        return settle.gyro_sd_max_dps / gain

    def _settle_ceiling_s(self) -> float:
        settle = self.routine.settle
        if settle is not None and settle.ceiling_s is not None:
            return settle.ceiling_s
        return self.config.gimbal.settle_s

    def _device_failed(self, reason: str) -> None:
        """A device failed (a reader's callback, or the gimbal): abort the run if it uses the device, let
        supervision reopen it. The IMU of a slot the run leaves empty is not the run's: it goes on."""
        self._healthy.clear()
        if self._servos_down is not None or not self._active or any(
                r.error is not None for r in self._active.values()):
            self._abort_reason = self._abort_reason or reason
            self._abort.set()
        self._trouble.set()

    def _servos_failed(self, reason: str) -> None:
        if self._servos_down is None:
            self._servos_down = reason
        self._device_failed(reason)

    def abort(self, reason: str, run_id: str | None = None) -> None:
        """Stop the current run at once (operator). With ``run_id``: only that run, also if it has not begun
        yet (it then aborts as it begins, with ``reason``)."""
        with self._run_lock:
            if run_id is not None and run_id != self._run_id:
                self._cancelled[run_id] = reason
                return
            self._abort_reason = reason
            self._abort.set()

    @property
    def run_id(self) -> str | None:
        """The id of the run in progress, or None when the station is idle."""
        return self._run_id

    @property
    def degraded_reason(self) -> str:
        """Why the station is degraded (a device down and being reopened), or "" while every device works."""
        return self._degraded_reason if not self._healthy.is_set() else ""

    @property
    def maestro_down(self) -> str | None:
        """Why the Maestro is down, or None while it works."""
        return self._servos_down

    def shutdown(self, reason: str) -> None:
        """Stop for good (a stop signal): the run in progress, a wait for a device or the solver and the
        reopen backoff all end at once; no run starts after this."""
        self._stop_reason = reason
        self._closing.set()
        self._trouble.set()
        self.abort(reason)

    @property
    def healthy(self) -> bool:
        return self._healthy.is_set()

    # -- supervision ---------------------------------------------------------------------------------
    def _down(self) -> dict[str, str]:
        """The devices that are down, by name, with the reason."""
        down = {f"imu{slot}": r.error for slot, r in self.readers.items() if r.error is not None}
        if self._servos_down is not None:
            down["maestro"] = self._servos_down
        return down

    def _reopen(self, name: str) -> str | None:
        """Open the device ``name`` again from the configuration; None when it worked, else why not."""
        try:
            if name == "maestro":
                with suppress(Exception):  # the old port may fail to close as well
                    self.servos.close()
                servos = self._reopen_servos(self.config)
                probe = getattr(servos, "probe", None)
                if probe is not None:
                    try:
                        probe()  # open is not enough: a Maestro must answer on it
                    except BaseException:
                        servos.close()
                        raise
                self.servos = servos
                self.gimbal.servos = servos
                self._servos_down = None
            else:
                slot = int(name[3:])
                self.readers[slot].replace(self._reopen_imu(self._slot_config(slot)))
        except (LinecalError, OSError) as exc:
            return str(exc)
        log.info("%s opened again", name)
        return None

    def _supervise(self) -> None:
        sup = self.config.supervision
        failed = 0
        backoff_s = sup.backoff_first_s
        while not self._closing.is_set():
            self._trouble.wait()
            if self._closing.is_set():
                return
            self._trouble.clear()
            down = self._down()
            if not down:
                failed, backoff_s = 0, sup.backoff_first_s
                if not self._healthy.is_set():
                    self._degraded_reason = ""
                    self._healthy.set()
                    log.info("station %s: every device works again", self.config.station)
                    self._publish_health()
                continue
            self._healthy.clear()
            self._degraded_reason = "; ".join(down.values())
            self._publish_health()
            log.warning("station %s degraded (%s): opening again in %g s", self.config.station,
                        self._degraded_reason, backoff_s)
            if not self.clock.sleep(backoff_s, self._closing):
                return
            still = {name: why for name in down if (why := self._reopen(name)) is not None}
            # an IMU that opens is not yet one that works: only samples reset the count of attempts
            still.update(self._await_samples([name for name in down if name != "maestro" and name not in still]))
            if self._closing.is_set():
                return
            if still:
                failed += 1
                backoff_s = min(backoff_s * 2, sup.backoff_max_s)
                self._degraded_reason = "; ".join(f"{name}: {why}" for name, why in still.items())
                log.warning("station %s: reopen attempt %d of %d failed: %s", self.config.station, failed,
                            sup.reopen_attempts, self._degraded_reason)
                if failed >= sup.reopen_attempts:
                    self._give_up(failed)
                    return
            else:
                failed, backoff_s = 0, sup.backoff_first_s
            self._trouble.set()  # look again: retry what is still down, or confirm that all is well

    def _await_samples(self, names: list[str]) -> dict[str, str]:
        """Wait until the IMUs ``names``, just opened again, deliver a sample; the ones that did not (failed at
        once, or silent for ``FIRST_SAMPLE_WAIT_S``), each with why. A silent one is failed, so it is opened again."""
        readers = {name: self.readers[int(name[3:])] for name in names}
        waited_s = 0.0
        real_deadline = time.monotonic() + FIRST_SAMPLE_MIN_REAL_S
        while not self._closing.is_set():
            waiting = [r for r in readers.values() if not r.seen_sample and r.error is None]
            if not waiting or (waited_s >= FIRST_SAMPLE_WAIT_S and time.monotonic() >= real_deadline):
                break
            waiting[0].wait_first_sample(0.01, self._closing)  # a real pause, also on a clock that takes none
            self.clock.sleep(_SAMPLE_WAIT_STEP_S, self._closing)
            waited_s += _SAMPLE_WAIT_STEP_S
        out: dict[str, str] = {}
        for name, r in readers.items():
            if r.error is None and not r.seen_sample and not self._closing.is_set():
                r.fail(f"opened again, but it sent no sample within {FIRST_SAMPLE_WAIT_S:g} s; check that it "
                       "streams (its baud rate and output format)")
            if r.error is not None:
                out[name] = r.error
        return out

    def _give_up(self, attempts: int) -> None:
        self.lost_reason = (
            f"station {self.config.station} gave up after {attempts} failed attempts in a row to open its devices "
            f"again ({self._degraded_reason}); check the cables and ports (the limit is reopen_attempts in "
            "[supervision] of the station file)")
        log.error("%s", self.lost_reason)
        self.lost.set()
        self._abort_reason = self._abort_reason or self.lost_reason
        self._abort.set()
        self._publish_health()
        if self.on_lost is not None:
            self.on_lost()

    def _publish_health(self) -> None:
        try:
            self._publish_state(self._last_target, self._last_reported, False,
                                "degraded" if self._degraded_reason else "idle", force=True)
        except LinecalError as exc:  # the bus is gone too: the log still says it
            log.error("could not publish the station's health: %s", exc)

    def _wait_devices(self, slots: list[int]) -> None:
        """Wait until the Maestro and the IMUs of ``slots`` work; a stop, an abort or giving up end it."""
        logged = False
        while True:
            self._check_abort()
            if self.lost.is_set():
                raise DeviceError(self.lost_reason)
            down = self._down()
            busy = [name for name in down if name == "maestro" or int(name[3:]) in slots]
            if not busy:  # a device of an empty slot may stay down: this run does not need it
                return
            if not logged and busy:
                log.warning("run waits for its devices: %s", "; ".join(down[n] for n in busy))
                logged = True
            self._abort.wait(0.1)  # the supervision thread reopens them; polling keeps this wait simple

    # -- state ---------------------------------------------------------------------------------------
    def _publish_state(self, target: Pose, reported: Pose, moving: bool, phase: str, force: bool = False) -> None:
        with self._state_lock:  # the run and the supervision thread both publish it
            now = time.monotonic()
            if not force and now - self._last_state < 0.05:
                return
            self._last_state = now
            self._last_target, self._last_reported = target, reported
            reason = self._degraded_reason
            self.publisher.state(self._state(target, reported, moving, phase, reason))

    def _state(self, target: Pose, reported: Pose, moving: bool, phase: str, reason: str) -> GimbalState:
        verify = self.routine.verify
        expected = max(self.routine.segments_expected() + (len(verify.poses_deg) if verify else 0), 1)
        done = self._segments_done + self._verified_done
        return GimbalState(
            station=self.config.station, run_id=self._run_id, target=target, reported=reported, moving=moving,
            step=self._step, steps=len(self.routine.steps), progress=min(done / expected, 1.0),
            phase=phase, t_s=self.clock.now(), health="degraded" if reason else "ok", degraded_reason=reason,
        )

    def _move(self, pose: Pose, phase: str, settle_by_gyro: bool = True) -> Pose:
        """Move to ``pose`` and settle: the gimbal's fixed settle time, or with settle detection until the
        gyro says it is still (``settle_by_gyro``) or for the whole ceiling."""
        def on_poll(reported: Pose, moving: bool) -> None:
            self._publish_state(pose, reported, moving, phase)
            self._check_abort()

        detect = self._settle_sd_max_counts is not None
        try:
            arrived = self.gimbal.move(pose, self._abort, on_poll, settle=not detect)
        except DeviceError as exc:
            self._check_abort()
            self._servos_failed(str(exc))
            raise
        self._check_abort()
        if detect and settle_by_gyro:
            self._await_stillness()
        elif detect:
            self._wait(self._settle_ceiling_s())
        self._publish_state(pose, arrived, False, phase, force=True)
        return arrived

    def _await_stillness(self) -> float:
        """Settle detection: wait in windows of ``window_s`` until the raw gyro of every slot of the run is
        still, at most the ceiling; the time waited. Still: on every axis the sd over the window at most the
        limit (no ringing) and its mean within the limit of the mean at the last still segment (no servo
        still catching up with its pulse at a steady rate, which a spread alone does not see). Before the
        run's first still segment there is no such mean: that move waits the ceiling."""
        settle, limit = self.routine.settle, self._settle_sd_max_counts
        assert settle is not None and limit is not None
        ceiling_s = self._settle_ceiling_s()
        t0 = self.clock.now()
        self._mark()  # the first window starts when the pulses arrived
        while (left := ceiling_s - (self.clock.now() - t0)) > 1e-9:
            self._wait(min(settle.window_s, left))
            stats = self._mark().stats
            # fewer than two samples tell nothing: the window is waited again
            if all(st.count >= 2 and slot in self._still_gyro and float(st.sd[3:6].max()) <= limit
                   and float(abs(st.mean[3:6] - self._still_gyro[slot]).max()) <= limit
                   for slot, st in stats.items()):
                break
        return self.clock.now() - t0

    def _check_abort(self) -> None:
        if self._closing.is_set():
            raise DeviceError(self._stop_reason or "the station is stopping")
        if self._abort.is_set():
            raise DeviceError(self._abort_reason or "run aborted")

    def _wait(self, seconds: float) -> None:
        if not self.clock.sleep(seconds, self._abort):
            self._check_abort()

    # -- segments ------------------------------------------------------------------------------------
    def _mark(self) -> _Mark:
        marks = {slot: r.mark() for slot, r in self._active.items()}
        # the clock is read as the marks are taken: what the devices had sent by now
        return _Mark(self.clock.now(), {s: m[0] for s, m in marks.items()}, {s: m[1] for s, m in marks.items()})

    def _check_samples(self, kind: SegmentKind, pose: Pose, first: _Mark, end: _Mark) -> None:
        for slot in first.seq:
            if end.seq[slot] <= first.seq[slot]:
                reason = (f"IMU slot {slot} delivered no samples during a {kind.value} segment at {pose}; "
                          "check its cable and that it streams.")
                self._check_abort()  # a reader that failed says why itself
                self.readers[slot].fail(reason)  # a silent device is opened again too
                raise DeviceError(reason)

    def _dwell(self, kind: SegmentKind, pose: Pose, first: _Mark, seconds: float) -> tuple[_Mark, list[str]]:
        """Wait ``seconds`` at ``pose``: the segment's end mark, and what shows the unit was not still."""
        self._wait(seconds)
        end = self._mark()
        self._check_samples(kind, pose, first, end)
        moving = self._moving(end)
        if not moving:  # the gyro's mean at rest, for settle detection
            self._still_gyro = {slot: st.mean[3:6].copy() for slot, st in end.stats.items() if st.count >= 2}
        return end, moving

    def _moving(self, end: _Mark) -> list[str]:
        """Per slot, what shows the unit was not still during the segment that ended at ``end``."""
        lim = self.config.stillness
        found = []
        for slot, st in sorted(end.stats.items()):
            if st.count < 2:
                continue
            parts = []
            for what, sd, limit in (("gyro", st.sd[3:6], lim.gyro_sd_max_counts),
                                    ("accelerometer", st.sd[0:3], lim.accel_sd_max_counts)):
                if float(sd.max()) > limit:
                    parts.append(f"{what} sd {' '.join(f'{v:.1f}' for v in sd)} counts (x y z; limit {limit:g})")
            if parts:
                found.append(f"slot {slot}: " + ", ".join(parts))
        return found

    def _segment(self, run_id: str, kind: SegmentKind, pose: Pose, first: _Mark, end: _Mark, expected_s: float | None,
                 rotation: tuple[str, float] | None = None) -> None:
        """Publish the segment from ``first`` to ``end`` (checked by ``_check_samples``)."""
        self.publisher.event(Segment(
            run_id=run_id, index=self._segments_done, step=self._step, kind=kind, pose=pose,
            rotation_axis=rotation[0] if rotation else None,  # type: ignore[arg-type]
            rotation_angle_deg=rotation[1] if rotation else None,
            ranges=[SlotRange(slot=s, first_seq=first.seq[s], end_seq=end.seq[s]) for s in sorted(first.seq)],
            t_first_s=first.t_s, t_end_s=end.t_s, expected_s=expected_s,
        ))
        self._segments_done += 1

    def _not_still(self, where: str, first_try: list[str], again: list[str]) -> NotStillError:
        return NotStillError(
            f"{where} was not still, measured twice: first {'; '.join(first_try)}; again {'; '.join(again)}. "
            "The gimbal moves where it should be still: check its axes for play, a loose unit in its slot, or "
            "vibration near it (the limits are the [stillness] section of the station file).")

    def _grid(self, run_id: str, step: GridStep | PosesStep) -> None:
        poses = step.poses()
        for index, pose in enumerate(poses):
            moved: list[str] = []
            for attempt in range(2):  # a pose found moving is measured once more
                here = self._move(pose, "static")
                first = self._mark()
                end, moving = self._dwell(SegmentKind.STATIC, here, first, step.dwell_s)
                if not moving:
                    self._segment(run_id, SegmentKind.STATIC, here, first, end, step.dwell_s)
                    break
                where = f"static pose {index} of {len(poses)} in step {self._step} ({_angles(pose)})"
                if attempt:
                    raise self._not_still(where, moved, moving)
                moved = moving
                log.warning("%s moved during its dwell (%s); measuring it again", where, "; ".join(moving))

    def _rotation(self, run_id: str, step: RotationStep) -> None:
        sign = rotation_sign(step, self.config.gimbal.mounting_deg)
        ax = self.config.gimbal.axis(step.gimbal_axis)
        start_q = ax.to_qus(step.start_deg, step.gimbal_axis)
        end_q = ax.to_qus(step.end_deg, step.gimbal_axis)
        angle = sign * (ax.to_deg(end_q) - ax.to_deg(start_q))  # what the quantised targets really turn
        rotation = (step.axis, angle)
        move_s = self.expected_move_s(step.gimbal_axis, abs(ax.to_deg(end_q) - ax.to_deg(start_q)), step.speed)
        moved: list[str] = []
        for attempt in range(2):  # a rotation whose still windows moved is measured once more
            start = self._move(step.start_pose(), "still", settle_by_gyro=False)  # see _rotate
            m0 = self._mark()
            m1, moving = self._dwell(SegmentKind.STILL_BEFORE, start, m0, step.still_s)
            where = f"the still window before rotation {step.axis} in step {self._step} ({_angles(step.start_pose())})"
            if not moving:
                # the three segments are contiguous: each starts where the one before it ended
                end = self._rotate(step)
                m2 = self._mark()
                self._check_samples(SegmentKind.ROTATION, end, m1, m2)
                m3, moving = self._dwell(SegmentKind.STILL_AFTER, end, m2, step.still_s)
                where = f"the still window after rotation {step.axis} in step {self._step} ({_angles(step.end_pose())})"
                if not moving:
                    self._segment(run_id, SegmentKind.STILL_BEFORE, start, m0, m1, step.still_s, rotation)
                    self._segment(run_id, SegmentKind.ROTATION, end, m1, m2, move_s, rotation)
                    self._segment(run_id, SegmentKind.STILL_AFTER, end, m2, m3, step.still_s, rotation)
                    return
            if attempt:
                raise self._not_still(where, moved, moving)
            moved = moving
            log.warning("%s was not still (%s); measuring the rotation again", where, "; ".join(moving))

    def _rotate(self, step: RotationStep) -> Pose:
        """The rotation's move, at the step's speed when it gives one (the axis's own speed after it). The
        moves of a rotation settle for the whole settle time even with settle detection: eq. 7 integrates
        the rotation segment alone, and the last hundredths of a degree of a servo still settling would be
        left to a still window, missing from the angle and moving the stationary mean (on the simulated
        servos, +3e-5 on every gyro gain)."""
        if step.speed is None:
            return self._move(step.end_pose(), f"rotation {step.axis}", settle_by_gyro=False)
        channel = self.config.gimbal.axis(step.gimbal_axis).channel
        try:
            self.servos.set_speed(channel, step.speed)
        except DeviceError as exc:
            self._servos_failed(str(exc))
            raise
        try:
            return self._move(step.end_pose(), f"rotation {step.axis}", settle_by_gyro=False)
        finally:
            with suppress(LinecalError, OSError):  # a failed Maestro is configured afresh by the next run
                self.servos.set_speed(channel, self.config.gimbal.axis(step.gimbal_axis).speed)

    def expected_move_s(self, gimbal_axis: str, span_deg: float, speed: int | None = None) -> float | None:
        """How long a move of ``span_deg`` on the axis should take, from Set Target to the end of the settle
        time: the Maestro's pulse ramp at the axis speed (or ``speed``), the settle time (the settle
        detection's ceiling) and one poll. None without a speed limit (the servo's own slew rate is not
        configured)."""
        g = self.config.gimbal
        if speed is not None:
            g = g.model_copy(update={gimbal_axis: g.axis(gimbal_axis).model_copy(update={"speed": speed})})
        dps = _axis_dps(g, gimbal_axis)
        if dps is None:
            return None
        return span_deg / dps + self._settle_ceiling_s() + g.poll_s

    def _wait_for_solver(self) -> None:
        waited = 0.0
        while not self.publisher.solver_present():
            if waited == 0.0 or waited >= 10.0:
                log.warning("no solver on the bus of line %s: waiting before starting the run (start the solver "
                            "service, or check the station's line name and router)", self.config.line)
                waited = 0.0
            if self._abort.wait(1.0) or self._closing.is_set():
                self._check_abort()
            waited += 1.0

    # -- run -----------------------------------------------------------------------------------------
    def _follow_to_rest(self) -> None:
        """After an abort the servos still travel to their last target: follow them there, publishing the
        angles, so a viewer does not keep the ones of the moment of the abort. Not when the Maestro is down
        or the station is stopping (its stop ends the wait at once)."""
        target, reported = self._last_target, self._last_reported
        if self.maestro_down or self._closing.is_set() or target == reported:
            return  # down, stopping, or not on the way anywhere

        def on_poll(reported: Pose, moving: bool) -> None:
            self._publish_state(target, reported, moving, "idle", force=not moving)  # the last one counts

        with suppress(LinecalError):
            self.gimbal.move(target, self._closing, on_poll, settle=False)

    def publish_idle(self) -> None:
        """Publish the idle state (no run, not moving), e.g. when the station starts taking commands."""
        self._publish_state(self._last_target, self._last_reported, False,
                            "degraded" if self.degraded_reason else "idle", force=True)

    def manual_move(self, pose: Pose | None) -> Pose:
        """Move the idle gimbal to ``pose`` (a jog), or send Go Home when ``pose`` is None, publishing its
        state while it moves; the reached pose. Refused (``LinecalError``) while a run is in progress or the
        Maestro is down; a stop of the station ends the wait."""
        with self._motion:
            if self._run_id is not None:
                raise LinecalError(f"run {self._run_id} is in progress on station {self.config.station}; jog and "
                                   "Go Home only when it is idle (abort the run first)")
            if self._servos_down is not None:
                raise DeviceError(f"the Maestro of station {self.config.station} is down ({self._servos_down}); "
                                  "it is being opened again, try once it is back")
            phase = "home" if pose is None else "jog"
            try:
                self.gimbal.configure()  # the axis speeds: a jog moves at the routine's pace
                if pose is None:
                    self.gimbal.home()
                    arrived = self._settle_home(phase)
                else:
                    arrived = self.gimbal.move(
                        pose, self._closing, lambda rep, moving: self._publish_state(pose, rep, moving, phase))
            except DeviceError as exc:
                if self._closing.is_set():
                    raise
                self._servos_failed(str(exc))
                raise
            self._publish_state(pose if pose is not None else arrived, arrived, False, "idle", force=True)
            return arrived

    def _settle_home(self, phase: str) -> Pose:
        """After Go Home: poll until the positions hold still for the settle time (the Maestro says
        nothing about where home is), or the move timeout."""
        g = self.gimbal.config
        last = self.gimbal.positions()
        still_since = self.clock.now()
        t_end = still_since + g.move_timeout_s
        while self.clock.now() - still_since < max(g.settle_s, g.poll_s) and self.clock.now() < t_end:
            if not self.clock.sleep(g.poll_s, self._closing):
                raise DeviceError("Go Home interrupted: the station is stopping")
            now = self.gimbal.positions()
            moved = now != last
            if moved:
                last, still_since = now, self.clock.now()
            self._publish_state(g.pose_of(now), g.pose_of(now), moved, phase)
        return g.pose_of(last)

    def run(self, serials: dict[int, str], run_id: str | None = None) -> RunOutcome:
        """Run the routine once for the units in ``serials`` (slot -> unit serial); slots not in it are empty
        and take no part in the run. ``run_id``: the id given out when the batch was accepted (a command's
        reply), else a new one. A manual move in progress finishes first."""
        with self._motion:
            return self._run(serials, run_id or new_run_id(self.config.station))

    def _run(self, serials: dict[int, str], run_id: str) -> RunOutcome:
        cfg = self.config
        unknown = sorted(set(serials) - set(self.readers))
        if unknown or not serials:
            raise LinecalError(f"no unit serial for any slot of station {cfg.station}; give at least one" if not serials
                               else f"slot(s) {unknown} are not slots of station {cfg.station} (its slots: "
                               f"{sorted(self.readers)})")
        slots = sorted(serials)
        self._segments_done = 0
        self._verified_done = 0
        with self._run_lock:
            self._run_id = run_id
            self._abort.clear()
            self._abort_reason = ""
            if (why := self._cancelled.pop(run_id, None)) is not None:  # aborted before it began
                self._abort_reason = why
                self._abort.set()
        self._active = {slot: self.readers[slot] for slot in slots}
        self._still_gyro = {}
        try:
            # a viewer sees the run at once, also while it waits for its devices or a solver
            self._publish_state(self._last_target, self._last_reported, False, "starting", force=True)
            self._check_abort()
            self._wait_devices(slots)
            self._wait_for_solver()
            wait_s = max(self.clock.real_seconds(FIRST_SAMPLE_WAIT_S), FIRST_SAMPLE_MIN_REAL_S)
            deadline = time.monotonic() + wait_s
            if silent := [slot for slot, r in self._active.items() if not r.seen_sample]:
                log.info("run %s waits up to %.3g s for the first samples of slot(s) %s", run_id, wait_s,
                         ", ".join(map(str, silent)))
            for slot, r in self._active.items():
                # a stop (SIGTERM) or an abort ends the wait at once, as a failed device does
                if not r.wait_first_sample(deadline - time.monotonic(), self._abort):
                    self._check_abort()
                    reason = f"IMU slot {slot} sends no samples; check its port and that it streams"
                    r.fail(reason)
                    raise DeviceError(reason)
            try:
                self.gimbal.configure()
            except DeviceError as exc:
                self._check_abort()
                self._servos_failed(str(exc))
                raise
            self._raw_output(serials)
            for slot, r in self._active.items():
                r.begin_run(run_id, serials[slot])
            self.publisher.event(RunStarted(
                station=cfg.station, line=cfg.line, run_id=run_id, started_at=_utc(),
                routine_name=self.routine.name, routine_hash=self.routine.digest(),
                routine=self.routine.model_dump(mode="json"), software_version=__version__,
                slots=[SlotInfo(slot=s.slot, unit_serial=serials[s.slot], rate_hz=self.readers[s.slot].source.rate_hz,
                                accel_range=s.accel_range, gyro_range=s.gyro_range, mag_range=s.mag_range,
                                counter=s.adapter.has_counter)
                       for s in cfg.slots if s.slot in serials],
                segments_expected=self.routine.segments_expected(), mounting_deg=cfg.gimbal.mounting_deg,
                product=self.product.model_dump(mode="json") if self.product is not None else None,
            ))
            log.info("run %s started: units %s", run_id, ", ".join(serials[s] for s in sorted(serials)))
            for i, step in enumerate(self.routine.steps):
                self._step = i
                if isinstance(step, GridStep | PosesStep):
                    self._grid(run_id, step)
                else:
                    self._rotation(run_id, step)
            blocks = {slot: r.end_run() for slot, r in self._active.items()}
            verify = self.routine.verify
            self.publisher.event(RunCompleted(run_id=run_id, ended_at=_utc(), segments=self._segments_done,
                                              blocks=blocks), ends_run=verify is None)
            log.info("run %s completed: %d segments", run_id, self._segments_done)
            unverified = self._verification(run_id, serials, verify) if verify is not None else ""
            self._publish_state(Pose(), Pose(), False, "done", force=True)
            return RunOutcome(run_id, True, unverified)
        except LinecalError as exc:
            for r in self.readers.values():
                r.end_run(publish=False)  # the run is void: its last samples are not needed
            reason = str(exc)
            log.error("run %s aborted: %s", run_id, reason)
            try:
                self.publisher.event(RunAborted(run_id=run_id, ended_at=_utc(), reason=reason))
            except LinecalError as bus_exc:  # the bus itself is gone: the solver sees the token vanish
                log.error("could not report the abort: %s", bus_exc)
            self._follow_to_rest()
            return RunOutcome(run_id, False, reason)
        finally:
            with self._run_lock:
                self._run_id = None
            self._active = {}
            with suppress(LinecalError):  # a viewer sees the station idle again (the bus may be gone)
                self.publish_idle()

    # -- verification --------------------------------------------------------------------------------
    def _verification(self, run_id: str, serials: dict[int, str], phase: VerifyPhase) -> str:
        """The routine's last phase: the solver's fit written into each unit (the product's writer; without
        one the solver applies it to raw counts, on the line), then read at the verification poses, and
        ``RunVerified`` published. Whatever goes wrong here (no fit in time, a write refused, an abort, a
        device) is said in the event: the fit's data are good, so the run is not aborted, but its units
        are not verified and the solver fails them."""
        writer = self._writer
        output: Literal["unit", "raw"] = "unit" if writer is not None else "raw"
        slots = {slot: SlotVerification(slot=slot, unit_serial=serials[slot], output=output,
                                        writer=writer.describe() if writer else "") for slot in self._active}
        poses: dict[int, list[VerifyPose]] = {slot: [] for slot in slots}
        reason = ""
        try:
            report = self._await_fit(run_id, phase.fit_wait_s)
            if report is None:
                raise LinecalError(f"no fit of run {run_id} from the solver within {phase.fit_wait_s:g} s "
                                   "(fit_wait_s of the routine's [verify]); the units were not verified")
            if report.final:  # failed: nothing was fitted, the solver has said its last word on the run
                log.warning("run %s: no verification, the solver failed the run: %s", run_id, report.reason)
                return f"not verified: the solver failed the run ({report.reason})"
            params = {u.unit_serial: u.parameters for u in report.units}
            measured: list[int] = []
            for slot, sv in slots.items():
                p = params.get(sv.unit_serial)
                if p is None:
                    slots[slot] = sv.model_copy(update={"skipped": True, "reason": "no parameters from the solver "
                                                        "(the unit's fit did not pass): not written"})
                    continue
                if writer is not None:
                    try:
                        said = write_unit(writer, self._unit_port(slot), sv.unit_serial, p,
                                          functools.partial(self._released, slot))
                    except LinecalError as exc:
                        log.error("run %s slot %d: %s", run_id, slot, exc)
                        slots[slot] = sv.model_copy(update={"reason": str(exc)})
                        continue
                    log.info("run %s slot %d: calibration of %s written (%s)", run_id, slot, sv.unit_serial, said)
                measured.append(slot)
            if measured:
                self._measure_verification(phase, measured, poses)
        except LinecalError as exc:
            reason = str(exc)
            log.error("run %s: verification cut short: %s", run_id, reason)
        # a phase cut short leaves every slot it was verifying short: each says so itself
        out = [sv.model_copy(update={"poses": poses[slot], "reason": sv.reason or (reason if not sv.skipped else "")})
               for slot, sv in sorted(slots.items())]
        try:
            self.publisher.event(RunVerified(run_id=run_id, ended_at=_utc(), slots=out, reason=reason))
        except LinecalError as exc:
            log.error("could not publish the verification of run %s: %s", run_id, exc)
        if reason:
            self._follow_to_rest()
        return f"verification cut short: {reason}" if reason else ""

    def _raw_output(self, serials: dict[int, str]) -> None:
        """Before the fit, every unit back to raw output (the product writer's ``raw_entry_point``): a unit
        tested again still holds the calibration written last time. A unit that will not is a failed device:
        the run is aborted naming it."""
        writer = self._writer
        if writer is None or writer.raw_entry_point is None:
            return
        for slot in self._active:
            try:
                said = raw_output(writer, self._unit_port(slot), serials[slot])
            except LinecalError as exc:
                raise DeviceError(f"IMU slot {slot}: {exc}; the fit needs raw counts") from exc
            log.debug("slot %d: %s", slot, said)

    def _await_fit(self, run_id: str, wait_s: float) -> RunReport | None:
        """The solver's first report on the run (``fitted``, or a final ``failed``); None after ``wait_s``
        real seconds. An abort or a stop ends the wait."""
        deadline = time.monotonic() + wait_s
        self._publish_state(self._last_target, self._last_reported, False, "waiting for the fit", force=True)
        while (left := deadline - time.monotonic()) > 0:
            self._check_abort()
            report = self.publisher.wait_report(run_id, min(left, 0.25), final=False)
            if report is not None:
                return report
        return None

    def _measure_verification(self, phase: VerifyPhase, slots: list[int], out: dict[int, list[VerifyPose]]) -> None:
        """Each verification pose: move (the whole settle: the move's samples are the gyro's rotation), then
        the dwell's mean; the move's own samples from the second pose on. Only ``slots`` are kept."""
        for i, pose in enumerate(phase.poses()):
            here = self._move(pose, "verify", settle_by_gyro=False)
            first = self._mark()  # its statistics: the move from the previous pose's dwell
            self._wait(phase.dwell_s)
            end = self._mark()
            self._check_samples(SegmentKind.STATIC, here, first, end)
            for slot in slots:
                move = _mean_of(first.stats[slot]) if i else None
                out[slot].append(VerifyPose(pose=here, dwell=_mean_of(end.stats[slot]), move=move,
                                            t_first_s=first.t_s, t_end_s=end.t_s))
            self._verified_done += 1

    @property
    def _writer(self) -> Writer | None:
        """The product's calibration writer; None: the verification applies the calibration on the line."""
        return self.product.writer if self.product is not None else None

    def _slot_config(self, slot: int) -> SlotConfig:
        return next(s for s in self.config.slots if s.slot == slot)

    def _unit_port(self, slot: int) -> SourcePort:
        """The slot's unit as a writer talks to it: its reader's current device (a reopened one replaces it)."""
        reader = self.readers[slot]
        return SourcePort(lambda: reader.source, self._slot_config(slot).port, slot)

    @contextlib.contextmanager
    def _released(self, slot: int) -> Iterator[None]:
        """The slot's port closed for a writer command, opened again after it (from the configuration); done
        once the device streams again, so that the next mark has its sample numbers."""
        cfg = self._slot_config(slot)
        with self.readers[slot].released(lambda: self._reopen_imu(cfg)):
            yield
        if why := self._await_samples([f"imu{slot}"]).get(f"imu{slot}"):
            raise DeviceError(why)

    def close(self) -> None:
        self._closing.set()
        self._trouble.set()
        self._supervisor.join(timeout=10)
        for r in self.readers.values():
            r.stop()
        self.servos.close()
        self.publisher.close()
