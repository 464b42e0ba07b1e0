"""Motion: the gimbal's moves and their settling. After each move the agent waits the gimbal's settle time,
or, with the routine's ``[settle]`` table, until the gyro of every slot says the gimbal is still (at most
that long; ``await_stillness``). After an abort the gimbal is followed to rest; idle, it is jogged and sent
home by hand."""

from __future__ import annotations

from contextlib import suppress

from shared.errors import ConfigError, DeviceError, LinecalError
from shared.product import Product
from shared.wire.messages import Pose
from stations.config import StationConfig
from stations.gimbal import Gimbal
from stations.gimbal_state import StateReporter
from stations.gimbal_travel import axis_dps
from stations.routine import RotationStep, Routine
from stations.run_context import RunContext
from stations.supervision import DeviceSupervisor


class Motion:
    def __init__(self, config: StationConfig, routine: Routine, product: Product | None, gimbal: Gimbal,
                 ctx: RunContext, state: StateReporter, devices: DeviceSupervisor) -> None:
        self.config = config
        self.routine = routine
        self.gimbal = gimbal
        self._ctx = ctx
        self._state = state
        self._devices = devices
        self._settle_sd_max_counts = self._settle_limit_counts(product)

    def _settle_limit_counts(self, product: Product | None) -> float | None:
        """The settle detection's limit on the raw gyro's sd, in counts (None: the fixed settle time)."""
        settle = self.routine.settle
        if settle is None:
            return None
        gain = settle.gyro_dps_per_count
        if gain is None and product is not None:
            gain = product.gyro.gain_nominal
        if gain is None:
            raise ConfigError(
                f"routine {self.routine.name!r} detects settling by the gyro in deg/s but station "
                f"{self.config.station} knows no gyro gain: give the station a product_file with a gyro "
                "gain_nominal, or gyro_dps_per_count in the routine's [settle] table")
        return settle.gyro_sd_max_dps / gain

    def settle_ceiling_s(self) -> float:
        settle = self.routine.settle
        if settle is not None and settle.ceiling_s is not None:
            return settle.ceiling_s
        return self.config.gimbal.settle_s

    def move(self, pose: Pose, phase: str, settle_by_gyro: bool = True) -> Pose:
        """Move to ``pose`` and settle: the gimbal's fixed settle time, or with settle detection until the
        gyro says it is still (``settle_by_gyro``) or for the whole ceiling."""
        def on_poll(reported: Pose, moving: bool) -> None:
            self._state.publish(pose, reported, moving, phase)
            self._ctx.check()

        detect = self._settle_sd_max_counts is not None
        try:
            arrived = self.gimbal.move(pose, self._ctx.aborted, on_poll, settle=not detect)
        except DeviceError as exc:
            self._ctx.check()
            self._devices.servos_failed(str(exc))
            raise
        self._ctx.check()
        if detect and settle_by_gyro:
            self.await_stillness()
        elif detect:
            self._ctx.wait(self.settle_ceiling_s())
        self._state.publish(pose, arrived, False, phase, force=True)
        return arrived

    def await_stillness(self) -> float:
        """Settle detection: wait in windows of ``window_s`` until the raw gyro of every slot of the run is
        still, at most the ceiling; the time waited. Still: on every axis the sd over the window at most the
        limit (no ringing) and its mean within the limit of the mean at the last still segment (no servo
        still catching up with its pulse at a steady rate, which a spread alone does not see). Before the
        run's first still segment there is no such mean: that move waits the ceiling."""
        settle, limit = self.routine.settle, self._settle_sd_max_counts
        assert settle is not None and limit is not None
        ctx = self._ctx
        ceiling_s = self.settle_ceiling_s()
        t0 = ctx.clock.now()
        ctx.mark()  # the first window starts when the pulses arrived
        while (left := ceiling_s - (ctx.clock.now() - t0)) > 1e-9:
            ctx.wait(min(settle.window_s, left))
            stats = ctx.mark().stats
            # fewer than two samples tell nothing: the window is waited again
            if all(st.count >= 2 and slot in ctx.still_gyro and float(st.sd[3:6].max()) <= limit
                   and float(abs(st.mean[3:6] - ctx.still_gyro[slot]).max()) <= limit
                   for slot, st in stats.items()):
                break
        return ctx.clock.now() - t0

    def rotate(self, step: RotationStep) -> Pose:
        """The rotation's move, at the step's speed when it gives one (the axis's own speed after it). The
        moves of a rotation settle for the whole settle time even with settle detection: eq. 7 integrates
        the rotation segment alone, and the last hundredths of a degree of a servo still settling would be
        left to a still window, missing from the angle and moving the stationary mean (on the simulated
        servos, +3e-5 on every gyro gain)."""
        if step.speed is None:
            return self.move(step.end_pose(), f"rotation {step.axis}", settle_by_gyro=False)
        channel = self.config.gimbal.axis(step.gimbal_axis).channel
        servos = self.gimbal.servos
        try:
            servos.set_speed(channel, step.speed)
        except DeviceError as exc:
            self._devices.servos_failed(str(exc))
            raise
        try:
            return self.move(step.end_pose(), f"rotation {step.axis}", settle_by_gyro=False)
        finally:
            with suppress(LinecalError, OSError):  # a failed Maestro is configured afresh by the next run
                servos.set_speed(channel, self.config.gimbal.axis(step.gimbal_axis).speed)

    def expected_move_s(self, gimbal_axis: str, span_deg: float, speed: int | None = None) -> float | None:
        """How long a move of ``span_deg`` on the axis should take, from Set Target to the end of the settle
        time: the Maestro's pulse ramp at the axis speed (or ``speed``), the settle time (the settle
        detection's ceiling) and one poll. None without a speed limit (the servo's own slew rate is not
        configured)."""
        g = self.config.gimbal
        if speed is not None:
            g = g.model_copy(update={gimbal_axis: g.axis(gimbal_axis).model_copy(update={"speed": speed})})
        dps = axis_dps(g, gimbal_axis)
        if dps is None:
            return None
        return span_deg / dps + self.settle_ceiling_s() + g.poll_s

    def follow_to_rest(self) -> None:
        """After an abort the servos still travel to their last target: follow them there, publishing the
        angles, so a viewer does not keep the ones of the moment of the abort. Not when the Maestro is down
        or the station is stopping (its stop ends the wait at once)."""
        target, reported = self._state.last_target, self._state.last_reported
        if self._devices.servos_down or self._ctx.closing.is_set() or target == reported:
            return  # down, stopping, or not on the way anywhere

        def on_poll(reported: Pose, moving: bool) -> None:
            self._state.publish(target, reported, moving, "idle", force=not moving)  # the last one counts

        with suppress(LinecalError):
            self.gimbal.move(target, self._ctx.closing, on_poll, settle=False)

    def manual(self, pose: Pose | None) -> Pose:
        """Move the idle gimbal to ``pose`` (a jog), or send Go Home when ``pose`` is None, publishing its
        state while it moves; the reached pose. A stop of the station ends the wait."""
        phase = "home" if pose is None else "jog"
        try:
            self.gimbal.configure()  # the axis speeds: a jog moves at the routine's pace
            if pose is None:
                self.gimbal.home()
                arrived = self._settle_home(phase)
            else:
                arrived = self.gimbal.move(
                    pose, self._ctx.closing, lambda rep, moving: self._state.publish(pose, rep, moving, phase))
        except DeviceError as exc:
            if self._ctx.closing.is_set():
                raise
            self._devices.servos_failed(str(exc))
            raise
        self._state.publish(pose if pose is not None else arrived, arrived, False, "idle", force=True)
        return arrived

    def _settle_home(self, phase: str) -> Pose:
        """After Go Home: poll until the positions hold still for the settle time (the Maestro says
        nothing about where home is), or the move timeout."""
        g = self.gimbal.config
        clock = self._ctx.clock
        last = self.gimbal.positions()
        still_since = clock.now()
        t_end = still_since + g.move_timeout_s
        while clock.now() - still_since < max(g.settle_s, g.poll_s) and clock.now() < t_end:
            if not clock.sleep(g.poll_s, self._ctx.closing):
                raise DeviceError("Go Home interrupted: the station is stopping")
            now = self.gimbal.positions()
            moved = now != last
            if moved:
                last, still_since = now, clock.now()
            self._state.publish(g.pose_of(now), g.pose_of(now), moved, phase)
        return g.pose_of(last)
