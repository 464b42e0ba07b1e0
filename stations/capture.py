"""Segment capture: the routine's static poses and gyro rotations measured and published as segments.

A run publishes one ``Segment`` per static pose and three per gyro rotation (still before, rotation, still
after). Each carries the station clock at its first and end marks and how long it was expected to last, so
the solver can check durations and sample rates. A static pose, and the still windows of a rotation, must be
still: the spread of each slot's raw gyro and accelerometer samples is checked against the ``[stillness]``
limits; a segment that moved is measured once more, and if it moves again the run is aborted with the pose,
the slot and the figures.
"""

from __future__ import annotations

import logging

from shared.errors import DeviceError, LinecalError
from shared.wire.messages import Pose, Segment, SegmentKind, SlotRange
from stations.config import StationConfig
from stations.link import StationLink
from stations.motion import Motion
from stations.routine import GridStep, PosesStep, RotationStep, quantised_turn
from stations.run_context import Mark, RunContext
from stations.supervision import DeviceSupervisor

log = logging.getLogger("linecal.station")


class NotStillError(LinecalError):
    """A unit moved during a segment that must be still, in both measurements of it."""


def angles(pose: Pose) -> str:
    return f"pan {pose.pan_deg:g}, roll {pose.roll_deg:g}, tilt {pose.tilt_deg:g} deg"


class SegmentCapture:
    def __init__(self, config: StationConfig, ctx: RunContext, motion: Motion, devices: DeviceSupervisor,
                 events: StationLink) -> None:
        self.config = config
        self._ctx = ctx
        self._motion = motion
        self._devices = devices
        self._events = events

    def check_samples(self, kind: SegmentKind, pose: Pose, first: Mark, end: Mark) -> None:
        for slot in first.seq:
            if end.seq[slot] <= first.seq[slot]:
                reason = (f"IMU slot {slot} delivered no samples during a {kind.value} segment at {pose}; "
                          "check its cable and that it streams.")
                self._ctx.check()  # a reader that failed says why itself
                self._devices.readers[slot].fail(reason)  # a silent device is opened again too
                raise DeviceError(reason)

    def dwell(self, kind: SegmentKind, pose: Pose, first: Mark, seconds: float) -> tuple[Mark, list[str]]:
        """Wait ``seconds`` at ``pose``: the segment's end mark, and what shows the unit was not still."""
        self._ctx.wait(seconds)
        end = self._ctx.mark()
        self.check_samples(kind, pose, first, end)
        moving = self._moving(end)
        if not moving:  # the gyro's mean at rest, for settle detection
            self._ctx.still_gyro = {slot: st.mean[3:6].copy() for slot, st in end.stats.items() if st.count >= 2}
        return end, moving

    def _moving(self, end: Mark) -> list[str]:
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

    def segment(self, run_id: str, kind: SegmentKind, pose: Pose, first: Mark, end: Mark, expected_s: float | None,
                rotation: tuple[str, float] | None = None) -> None:
        """Publish the segment from ``first`` to ``end`` (checked by ``check_samples``)."""
        ctx = self._ctx
        self._events.event(Segment(
            run_id=run_id, index=ctx.segments_done, step=ctx.step, kind=kind, pose=pose,
            rotation_axis=rotation[0] if rotation else None,  # type: ignore[arg-type]
            rotation_angle_deg=rotation[1] if rotation else None,
            ranges=[SlotRange(slot=s, first_seq=first.seq[s], end_seq=end.seq[s]) for s in sorted(first.seq)],
            t_first_s=first.t_s, t_end_s=end.t_s, expected_s=expected_s,
        ))
        ctx.segments_done += 1

    @staticmethod
    def _not_still(where: str, first_try: list[str], again: list[str]) -> NotStillError:
        return NotStillError(
            f"{where} was not still, measured twice: first {'; '.join(first_try)}; again {'; '.join(again)}. "
            "The gimbal moves where it should be still: check its axes for play, a loose unit in its slot, or "
            "vibration near it (the limits are the [stillness] section of the station file).")

    def grid(self, run_id: str, step: GridStep | PosesStep) -> None:
        poses = step.poses()
        for index, pose in enumerate(poses):
            moved: list[str] = []
            for attempt in range(2):  # a pose found moving is measured once more
                here = self._motion.move(pose, "static")
                first = self._ctx.mark()
                end, moving = self.dwell(SegmentKind.STATIC, here, first, step.dwell_s)
                if not moving:
                    self.segment(run_id, SegmentKind.STATIC, here, first, end, step.dwell_s)
                    break
                where = f"static pose {index} of {len(poses)} in step {self._ctx.step} ({angles(pose)})"
                if attempt:
                    raise self._not_still(where, moved, moving)
                moved = moving
                log.warning("%s moved during its dwell (%s); measuring it again", where, "; ".join(moving))

    def rotation(self, run_id: str, step: RotationStep) -> None:
        angle, span = quantised_turn(step, self.config.gimbal)
        rotation = (step.axis, angle)
        move_s = self._motion.expected_move_s(step.gimbal_axis, span, step.speed)
        moved: list[str] = []
        ctx = self._ctx
        for attempt in range(2):  # a rotation whose still windows moved is measured once more
            start = self._motion.move(step.start_pose(), "still", settle_by_gyro=False)  # see Motion.rotate
            m0 = ctx.mark()
            m1, moving = self.dwell(SegmentKind.STILL_BEFORE, start, m0, step.still_s)
            where = f"the still window before rotation {step.axis} in step {ctx.step} ({angles(step.start_pose())})"
            if not moving:
                # the three segments are contiguous: each starts where the one before it ended
                end = self._motion.rotate(step)
                m2 = ctx.mark()
                self.check_samples(SegmentKind.ROTATION, end, m1, m2)
                m3, moving = self.dwell(SegmentKind.STILL_AFTER, end, m2, step.still_s)
                where = f"the still window after rotation {step.axis} in step {ctx.step} ({angles(step.end_pose())})"
                if not moving:
                    self.segment(run_id, SegmentKind.STILL_BEFORE, start, m0, m1, step.still_s, rotation)
                    self.segment(run_id, SegmentKind.ROTATION, end, m1, m2, move_s, rotation)
                    self.segment(run_id, SegmentKind.STILL_AFTER, end, m2, m3, step.still_s, rotation)
                    return
            if attempt:
                raise self._not_still(where, moved, moving)
            moved = moving
            log.warning("%s was not still (%s); measuring the rotation again", where, "; ".join(moving))
