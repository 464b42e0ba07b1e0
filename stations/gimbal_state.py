"""The gimbal's state as the station publishes it: target and reported angles, the run's phase and progress,
the station's health. The run and the supervision both publish it; a state at most every 50 ms unless it
counts (``force``)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from shared.errors import LinecalError
from shared.wire.messages import GimbalState, Pose, StationCounts
from stations.config import StationConfig
from stations.routine import Routine
from stations.run_context import RunContext

log = logging.getLogger("linecal.station")

#: Publishes a state (the station's bus link, or a test's recorder).
StateSink = Callable[[GimbalState], None]


class StateReporter:
    def __init__(self, config: StationConfig, routine: Routine, ctx: RunContext, sink: StateSink,
                 degraded: Callable[[], str], counts: Callable[[], StationCounts] | None = None) -> None:
        """``degraded``: why a device is down ("" while every device works); ``counts``: the station's
        counters, sent with every state."""
        self._counts = counts
        self.config = config
        self.routine = routine
        self._ctx = ctx
        self._sink = sink
        self._degraded = degraded
        self.last_target = Pose()
        self.last_reported = Pose()
        self._lock = threading.Lock()
        self._last_at = 0.0

    def publish(self, target: Pose, reported: Pose, moving: bool, phase: str, force: bool = False) -> None:
        with self._lock:  # the run and the supervision thread both publish it
            now = time.monotonic()
            if not force and now - self._last_at < 0.05:
                return
            self._last_at = now
            self.last_target, self.last_reported = target, reported
            self._sink(self._state(target, reported, moving, phase, self._degraded()))

    def publish_still(self, phase: str) -> None:
        """The gimbal where it last was, not moving, in ``phase``."""
        self.publish(self.last_target, self.last_reported, False, phase, force=True)

    def publish_health(self) -> None:
        try:
            self.publish_still("degraded" if self._degraded() else "idle")
        except LinecalError as exc:  # the bus is gone too: the log still says it
            log.error("could not publish the station's health: %s", exc)

    def _state(self, target: Pose, reported: Pose, moving: bool, phase: str, reason: str) -> GimbalState:
        verify = self.routine.verify
        expected = max(self.routine.segments_expected() + (len(verify.poses_deg) if verify else 0), 1)
        done = self._ctx.segments_done + self._ctx.verified_done
        return GimbalState(
            station=self.config.station, run_id=self._ctx.run_id, target=target, reported=reported, moving=moving,
            step=self._ctx.step, steps=len(self.routine.steps), progress=min(done / expected, 1.0),
            phase=phase, t_s=self._ctx.clock.now(), health="degraded" if reason else "ok", degraded_reason=reason,
            counts=self._counts() if self._counts is not None else None,
        )
