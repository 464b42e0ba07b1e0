"""The verification phase, the routine's last: the solver's fit written into each unit (the product's writer;
without one the solver applies it to raw counts, on the line), then read at the verification poses, and
``RunVerified`` published. Before the fit, every unit is put back to raw output (a unit tested again still
holds the calibration written last time)."""

from __future__ import annotations

import contextlib
import functools
import logging
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Literal

from shared.errors import DeviceError, LinecalError
from shared.logtext import LOGGED_REASON, printable
from shared.product import Product, Writer
from shared.wire.messages import RunVerified, SegmentKind, SlotVerification, VerifyMean, VerifyPose
from shared.wire.results import RunReport
from stations.capture import SegmentCapture
from stations.gimbal_state import StateReporter
from stations.link import StationLink
from stations.motion import Motion
from stations.reader import SegmentStats
from stations.routine import VerifyPhase
from stations.run_context import RunContext
from stations.supervision import DeviceSupervisor
from stations.writer import SourcePort, raw_output, write_unit

log = logging.getLogger("linecal.station")


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _mean_of(stats: SegmentStats) -> VerifyMean:
    return VerifyMean(count=stats.count, mean=[float(v) for v in stats.mean], sd=[float(v) for v in stats.sd])


class Verification:
    def __init__(self, product: Callable[[], Product | None], ctx: RunContext, motion: Motion,
                 capture: SegmentCapture, devices: DeviceSupervisor, link: StationLink,
                 state: StateReporter) -> None:
        """``product``: the station's product (the agent's, read at each run)."""
        self._product = product
        self._ctx = ctx
        self._motion = motion
        self._capture = capture
        self._devices = devices
        self._link = link
        self._state = state

    @property
    def writer(self) -> Writer | None:
        """The product's calibration writer; None: the verification applies the calibration on the line."""
        product = self._product()
        return product.writer if product is not None else None

    def run(self, run_id: str, serials: dict[int, str], phase: VerifyPhase) -> str:
        """The phase, ``RunVerified`` published; what cut it short ("" if nothing). Whatever goes wrong here
        (no fit in time, a write refused, an abort, a device) is said in the event: the fit's data are good,
        so the run is not aborted, but its units are not verified and the solver fails them."""
        writer = self.writer
        output: Literal["unit", "raw"] = "unit" if writer is not None else "raw"
        slots = {slot: SlotVerification(slot=slot, unit_serial=serials[slot], output=output,
                                        writer=writer.describe() if writer else "") for slot in self._ctx.active}
        poses: dict[int, list[VerifyPose]] = {slot: [] for slot in slots}
        reason = ""
        waited_s: float | None = None
        try:
            wait_start = time.monotonic()
            report = self._await_fit(run_id, phase.fit_wait_s)
            waited_s = time.monotonic() - wait_start
            if report is None:
                raise LinecalError(f"no fit of run {run_id} from the solver within {phase.fit_wait_s:g} s "
                                   "(fit_wait_s of the routine's [verify]); the units were not verified")
            if report.final:  # failed: nothing was fitted, the solver has said its last word on the run
                log.warning("run %s: no verification, the solver failed the run: %s", run_id,
                            printable(report.reason, LOGGED_REASON))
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
                                          functools.partial(self.released, slot))
                    except LinecalError as exc:
                        log.error("run %s slot %d: %s", run_id, slot, exc)
                        slots[slot] = sv.model_copy(update={"reason": str(exc)})
                        continue
                    log.info("run %s slot %d: calibration of %s written (%s)", run_id, slot, sv.unit_serial, said)
                measured.append(slot)
            if measured:
                self._measure(phase, measured, poses)
        except LinecalError as exc:
            reason = str(exc)
            log.error("run %s: verification cut short: %s", run_id, printable(reason, LOGGED_REASON))
        # a phase cut short leaves every slot it was verifying short: each says so itself
        out = [sv.model_copy(update={"poses": poses[slot], "reason": sv.reason or (reason if not sv.skipped else "")})
               for slot, sv in sorted(slots.items())]
        try:
            self._link.event(RunVerified(run_id=run_id, ended_at=utc_now(), slots=out, reason=reason,
                                         t_s=self._ctx.clock.now(), fit_wait_s=waited_s))
        except LinecalError as exc:
            log.error("could not publish the verification of run %s: %s", run_id, exc)
        if reason:
            self._motion.follow_to_rest()
        return f"verification cut short: {reason}" if reason else ""

    def unverified(self, run_id: str, serials: dict[int, str], reason: str) -> None:
        """``RunVerified`` for a phase that never began (the station was started again during it and gives it
        up, or cannot take it up): every slot says ``reason``, so the solver fails its unit's verification with
        it. A bus that cannot carry it is logged: the event is retained, for the solver to fetch."""
        writer = self.writer
        output: Literal["unit", "raw"] = "unit" if writer is not None else "raw"
        slots = [SlotVerification(slot=slot, unit_serial=serials[slot], output=output, reason=reason,
                                  writer=writer.describe() if writer else "") for slot in sorted(serials)]
        try:
            self._link.event(RunVerified(run_id=run_id, ended_at=utc_now(), slots=slots, reason=reason))
        except LinecalError as exc:
            log.error("could not publish the verification of run %s: %s", run_id, exc)

    def raw_output(self, serials: dict[int, str]) -> None:
        """Before the fit, every unit back to raw output (the product writer's ``raw_entry_point``): a unit
        tested again still holds the calibration written last time. A unit that will not is a failed device:
        the run is aborted naming it."""
        writer = self.writer
        if writer is None or writer.raw_entry_point is None:
            return
        for slot in self._ctx.active:
            try:
                said = raw_output(writer, self._unit_port(slot), serials[slot])
            except LinecalError as exc:
                raise DeviceError(f"IMU slot {slot}: {exc}; the fit needs raw counts") from exc
            log.debug("slot %d: %s", slot, said)

    def _await_fit(self, run_id: str, wait_s: float) -> RunReport | None:
        """The solver's first report on the run (``fitted``, or a final ``failed``); None after ``wait_s``
        real seconds. An abort or a stop ends the wait."""
        deadline = time.monotonic() + wait_s
        self._state.publish_still("waiting for the fit")
        while (left := deadline - time.monotonic()) > 0:
            self._ctx.check()
            report = self._link.wait_run_report(run_id, min(left, 0.25), final=False)
            if report is not None:
                return report
        return None

    def _measure(self, phase: VerifyPhase, slots: list[int], out: dict[int, list[VerifyPose]]) -> None:
        """Each verification pose: move (the whole settle: the move's samples are the gyro's rotation), then
        the dwell's mean; the move's own samples from the second pose on. Only ``slots`` are kept."""
        ctx = self._ctx
        for i, pose in enumerate(phase.poses()):
            here = self._motion.move(pose, "verify", settle_by_gyro=False)
            first = ctx.mark()  # its statistics: the move from the previous pose's dwell
            ctx.wait(phase.dwell_s)
            end = ctx.mark()
            self._capture.check_samples(SegmentKind.STATIC, here, first, end)
            for slot in slots:
                move = _mean_of(first.stats[slot]) if i else None
                out[slot].append(VerifyPose(pose=here, dwell=_mean_of(end.stats[slot]), move=move,
                                            t_first_s=first.t_s, t_end_s=end.t_s))
            ctx.verified_done += 1

    def _unit_port(self, slot: int) -> SourcePort:
        """The slot's unit as a writer talks to it: its reader's current device (a reopened one replaces it)."""
        reader = self._devices.readers[slot]
        return SourcePort(lambda: reader.source, self._devices.slot_config(slot).port, slot)

    @contextlib.contextmanager
    def released(self, slot: int) -> Iterator[None]:
        """The slot's port closed for a writer command, opened again after it (from the configuration); done
        once the device streams again, so that the next mark has its sample numbers."""
        devices = self._devices
        cfg = devices.slot_config(slot)
        with devices.readers[slot].released(lambda: devices.reopen_imu(cfg)):
            yield
        if why := devices.await_samples([f"imu{slot}"]).get(f"imu{slot}"):
            raise DeviceError(why)
