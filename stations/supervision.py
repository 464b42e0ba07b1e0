"""Device supervision: the station's IMUs (one reader each) and its Maestro, opened again when they fail.

An IMU whose port fails (a read error, the port gone) or a Maestro that fails during a run aborts the run in
progress; the device is then closed and opened again from the configuration (as at start-up), after a backoff
that doubles from ``backoff_first_s`` to ``backoff_max_s`` (``[supervision]``), while the gimbal state says
``degraded`` with the reason. A run started while a device is down waits for it. An attempt succeeds when the
device works, not when its port opens: a Maestro must answer, an IMU must deliver a sample within
``FIRST_SAMPLE_WAIT_S``. After ``reopen_attempts`` failed attempts in a row the supervisor gives up
(``lost``): the station command exits with its own code so that the service manager starts it afresh.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import suppress

import numpy as np

from shared.errors import DeviceError, LinecalError
from shared.wire.samples import SampleBlockHeader
from stations.config import SlotConfig, StationConfig
from stations.imu.base import ImuSource
from stations.maestro.driver import ServoController
from stations.reader import SlotReader
from stations.run_context import RunContext

log = logging.getLogger("linecal.station")

#: How long a device opened (at the start of a run, or again after it failed) has to deliver its first sample
#: (station clock seconds); a real IMU streams at once.
FIRST_SAMPLE_WAIT_S = 5.0
#: ... and at least this long in real time, as the reader threads need real time to pick the samples up.
FIRST_SAMPLE_MIN_REAL_S = 2.0
#: Step of the supervision's wait for those samples (station clock seconds): a virtual clock advances only
#: in sleeps, and simulated devices make samples only as it does.
_SAMPLE_WAIT_STEP_S = 0.05

ImuFactory = Callable[[SlotConfig], ImuSource]
ServoFactory = Callable[[StationConfig], ServoController]
SampleSink = Callable[[SampleBlockHeader, np.ndarray, np.ndarray], None]


class DeviceSupervisor:
    """``reopen_imu`` and ``reopen_servos`` open a device again after it failed (``build_station`` gives the
    ones that open it from the configuration, as at start-up)."""

    def __init__(self, config: StationConfig, servos: ServoController, imus: dict[int, ImuSource],
                 samples: SampleSink, ctx: RunContext, reopen_imu: ImuFactory, reopen_servos: ServoFactory,
                 on_servos: Callable[[ServoController], None]) -> None:
        """``on_servos``: told of the Maestro opened again (the gimbal drives it from then on)."""
        self.config = config
        self.servos = servos
        self.reopen_imu = reopen_imu
        self.reopen_servos = reopen_servos
        self._ctx = ctx
        self._on_servos = on_servos
        #: Why the Maestro is down (None while it works).
        self.servos_down: str | None = None
        self._healthy = threading.Event()  # every device works
        self._healthy.set()
        self._trouble = threading.Event()  # a device failed: the supervision thread looks
        #: Why devices are down, as the gimbal state says it ("" once every device works again).
        self.degraded = ""
        #: Set when the supervisor gave up reopening a device (``lost_reason`` says which and why).
        self.lost = threading.Event()
        self.lost_reason = ""
        #: Called (from the supervision thread) when it gives up.
        self.on_lost: Callable[[], None] | None = None
        #: Devices opened again that worked, and attempts that failed (counted for the plant's monitoring).
        self.reopens = 0
        self.reopens_failed = 0
        #: Publishes the station's health (the gimbal state); set by the agent.
        self.publish_health: Callable[[], None] = lambda: None
        self.readers = {
            s.slot: SlotReader(config.station, s.slot, imus[s.slot], samples, ctx.clock, s.block_samples,
                               self.device_failed)
            for s in config.slots
        }
        self._thread = threading.Thread(target=self._supervise, name=f"supervision {config.station}", daemon=True)

    def start(self) -> None:
        for r in self.readers.values():
            r.start()
        self._thread.start()

    @property
    def healthy(self) -> bool:
        return self._healthy.is_set()

    def device_failed(self, reason: str) -> None:
        """A device failed (a reader's callback, or the gimbal): abort the run if it uses the device, let
        supervision reopen it. The IMU of a slot the run leaves empty is not the run's: it goes on."""
        self._healthy.clear()
        active = self._ctx.active
        if self.servos_down is not None or not active or any(r.error is not None for r in active.values()):
            self._ctx.abort(reason, keep_first=True)
        self._trouble.set()

    def servos_failed(self, reason: str) -> None:
        if self.servos_down is None:
            self.servos_down = reason
        self.device_failed(reason)

    def wake(self) -> None:
        """Look at the devices now (a stop: the supervision thread ends)."""
        self._trouble.set()

    def slot_config(self, slot: int) -> SlotConfig:
        return next(s for s in self.config.slots if s.slot == slot)

    def down(self) -> dict[str, str]:
        """The devices that are down, by name, with the reason."""
        down = {f"imu{slot}": r.error for slot, r in self.readers.items() if r.error is not None}
        if self.servos_down is not None:
            down["maestro"] = self.servos_down
        return down

    def _reopen(self, name: str) -> str | None:
        """Open the device ``name`` again from the configuration; None when it worked, else why not."""
        try:
            if name == "maestro":
                with suppress(Exception):  # the old port may fail to close as well
                    self.servos.close()
                servos = self.reopen_servos(self.config)
                probe = getattr(servos, "probe", None)
                if probe is not None:
                    try:
                        probe()  # open is not enough: a Maestro must answer on it
                    except BaseException:
                        servos.close()
                        raise
                self.servos = servos
                self._on_servos(servos)
                self.servos_down = None
            else:
                slot = int(name[3:])
                self.readers[slot].replace(self.reopen_imu(self.slot_config(slot)))
        except (LinecalError, OSError) as exc:
            self.reopens_failed += 1
            return str(exc)
        self.reopens += 1
        log.info("%s opened again", name)
        return None

    def _supervise(self) -> None:
        sup = self.config.supervision
        closing = self._ctx.closing
        failed = 0
        backoff_s = sup.backoff_first_s
        while not closing.is_set():
            self._trouble.wait()
            if closing.is_set():
                return
            self._trouble.clear()
            down = self.down()
            if not down:
                failed, backoff_s = 0, sup.backoff_first_s
                if not self._healthy.is_set():
                    self.degraded = ""
                    self._healthy.set()
                    log.info("station %s: every device works again", self.config.station)
                    self.publish_health()
                continue
            self._healthy.clear()
            self.degraded = "; ".join(down.values())
            self.publish_health()
            log.warning("station %s degraded (%s): opening again in %g s", self.config.station, self.degraded,
                        backoff_s)
            if not self._ctx.clock.sleep(backoff_s, closing):
                return
            still = {name: why for name in down if (why := self._reopen(name)) is not None}
            # an IMU that opens is not yet one that works: only samples reset the count of attempts
            still.update(self.await_samples([name for name in down if name != "maestro" and name not in still]))
            if closing.is_set():
                return
            if still:
                failed += 1
                backoff_s = min(backoff_s * 2, sup.backoff_max_s)
                self.degraded = "; ".join(f"{name}: {why}" for name, why in still.items())
                log.warning("station %s: reopen attempt %d of %d failed: %s", self.config.station, failed,
                            sup.reopen_attempts, self.degraded)
                if failed >= sup.reopen_attempts:
                    self._give_up(failed)
                    return
            else:
                failed, backoff_s = 0, sup.backoff_first_s
            self._trouble.set()  # look again: retry what is still down, or confirm that all is well

    def await_samples(self, names: list[str]) -> dict[str, str]:
        """Wait until the IMUs ``names``, just opened again, deliver a sample; the ones that did not (failed at
        once, or silent for ``FIRST_SAMPLE_WAIT_S``), each with why. A silent one is failed, so it is opened again."""
        closing = self._ctx.closing
        readers = {name: self.readers[int(name[3:])] for name in names}
        waited_s = 0.0
        real_deadline = time.monotonic() + FIRST_SAMPLE_MIN_REAL_S
        while not closing.is_set():
            waiting = [r for r in readers.values() if not r.seen_sample and r.error is None]
            if not waiting or (waited_s >= FIRST_SAMPLE_WAIT_S and time.monotonic() >= real_deadline):
                break
            waiting[0].wait_first_sample(0.01, closing)  # a real pause, also on a clock that takes none
            self._ctx.clock.sleep(_SAMPLE_WAIT_STEP_S, closing)
            waited_s += _SAMPLE_WAIT_STEP_S
        out: dict[str, str] = {}
        for name, r in readers.items():
            if r.error is None and not r.seen_sample and not closing.is_set():
                r.fail(f"opened again, but it sent no sample within {FIRST_SAMPLE_WAIT_S:g} s; check that it "
                       "streams (its baud rate and output format)")
            if r.error is not None:
                out[name] = r.error
        return out

    def _give_up(self, attempts: int) -> None:
        self.lost_reason = (
            f"station {self.config.station} gave up after {attempts} failed attempts in a row to open its devices "
            f"again ({self.degraded}); check the cables and ports (the limit is reopen_attempts in "
            "[supervision] of the station file)")
        log.error("%s", self.lost_reason)
        self.lost.set()
        self._ctx.abort(self.lost_reason, keep_first=True)
        self.publish_health()
        if self.on_lost is not None:
            self.on_lost()

    def wait_devices(self, slots: list[int]) -> None:
        """Wait until the Maestro and the IMUs of ``slots`` work; a stop, an abort or giving up end it."""
        logged = False
        while True:
            self._ctx.check()
            if self.lost.is_set():
                raise DeviceError(self.lost_reason)
            down = self.down()
            busy = [name for name in down if name == "maestro" or int(name[3:]) in slots]
            if not busy:  # a device of an empty slot may stay down: this run does not need it
                return
            if not logged and busy:
                log.warning("run waits for its devices: %s", "; ".join(down[n] for n in busy))
                logged = True
            self._ctx.aborted.wait(0.1)  # the supervision thread reopens them; polling keeps this wait simple

    def close(self) -> None:
        self._trouble.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        for r in self.readers.values():
            r.stop()
        self.servos.close()
