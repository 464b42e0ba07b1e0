"""The Maestro over a serial port (pyserial URL: ``/dev/ttyACM0``, a pty path, ``linecalsim://...``).

A Maestro speaks only when asked, answers its queries in order, and every answer has a fixed length (Get
Position and Get Errors 2 bytes, Get Moving State 1). Replies carry no tag, so the driver keeps question
and answer paired by order, length and time:

- stale input is cleared on open and before every query: a Maestro never talks unasked, so bytes waiting
  before a question are not its answer (an earlier process's late reply, or another device);
- an answer must be complete within ``timeout_s``. One that is late is not an error yet: the driver asks
  the same question again, up to ``retries`` times (so a Maestro that stays silent is reported after
  ``(retries + 1) * timeout_s``). It counts the bytes the earlier askings still owe: those answers come
  first, so that many bytes are discarded and the ones after them answer the latest asking. A late answer
  is neither taken for the answer in time nor left on the line for the next question;
- nothing may follow an answer; after a retry or a resync the driver waits ``quiet_s`` to be sure. Bytes
  behind an answer make it doubtful: the driver waits for the line to be quiet (discarding them, however
  many) and asks again;
- a question given up after late answers may still get the rest: the next question first waits for them
  (up to the retry budget, ``(retries + 1) * timeout_s``). After any failed question the next one waits
  for quiet and checks its own answer for anything behind it. So a late byte pair is discarded, never
  taken as the answer to a later query;
- a port that keeps sending without being asked (an IMU streaming text) is refused as not a Maestro.

The error of a question given up says which it was: nothing came at all ("no Maestro answers on this
port"), or the Maestro answered, but every answer came after its ``timeout_s`` ("answered late N times").
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

from shared.errors import ConfigError, DeviceError
from stations.maestro import protocol as p
from stations.serialport import PORT_ERRORS, close_port, describe_port_error, open_port

log = logging.getLogger("linecal.station")

#: Longest silence the driver waits for after a failed query, before the line counts as quiet (seconds).
QUIET_S = 0.05
#: How long bytes may keep coming unasked before the port is declared not a Maestro's (seconds).
STREAMING_S = 0.5
#: Get Position answers in quarter-microseconds, 14 bits like the targets.
MAX_POSITION_QUS = 0x3FFF
#: How many times a query whose answer is late (or doubtful) is asked again before the driver gives up.
RETRIES = 4
#: Pause between looks at the input while waiting for quiet (seconds).
_POLL_S = 0.002


class ServoController(Protocol):
    """What the gimbal needs from a servo controller."""

    def set_target(self, channel: int, target_qus: int) -> None: ...
    def set_speed(self, channel: int, speed: int) -> None: ...
    def set_acceleration(self, channel: int, acceleration: int) -> None: ...
    def get_position(self, channel: int) -> int: ...
    def get_errors(self) -> list[str]: ...
    def go_home(self) -> None: ...
    def close(self) -> None: ...


class NotAMaestroError(DeviceError):
    """Something answers on the port, but not as a Maestro does."""


class MaestroDriver:
    """Compact protocol, or the Pololu protocol when ``device`` is given. Thread-safe: one command and its
    reply at a time. Every read has a timeout; a short or overlong reply raises ``DeviceError`` naming port
    and command once ``retries`` more askings did not get an answer either; the driver resynchronises before
    its next query.

    ``stale_bytes`` counts bytes discarded because they were not the answer to the query being made;
    ``late_answers`` the askings whose answer came after ``timeout_s`` (discarded, the question asked again)."""

    def __init__(self, port: str, *, device: int | None = None, baudrate: int = 115200,
                 timeout_s: float = 0.2, quiet_s: float = QUIET_S, retries: int = RETRIES) -> None:
        if device is not None and not 0 <= device <= 127:
            raise ConfigError(f"Maestro device number {device} is outside 0..127; give the number set in the Maestro "
                              "Control Center (12 by default), or none for the compact protocol")
        if retries < 0:
            raise ConfigError(f"Maestro retries {retries} is negative; give 0 (ask once) or more")
        self.port = port
        self.device = device
        self.timeout_s = timeout_s
        self.quiet_s = quiet_s
        self.retries = retries
        self.stale_bytes = 0
        self.late_answers = 0
        # bytes a given-up question may still get, and until when (monotonic) the next question waits for them
        self._owed = 0
        self._owed_until = 0.0
        self._lock = threading.Lock()
        self._serial = open_port(port, baudrate=baudrate, timeout_s=timeout_s, what="Maestro")
        self._synced = False
        self._verify_next = True
        try:
            with self._lock:
                self._resync("opening the port")
        except BaseException:
            close_port(self._serial)
            raise

    # -- bytes ---------------------------------------------------------------------------------------
    def _io_error(self, what: str, exc: BaseException) -> DeviceError:
        # every port call is translated here: pyserial raises SerialException, a bare OSError (in_waiting on a
        # port that is gone) or termios.error (flushing it), see stations.serialport
        return DeviceError(f"Maestro on {self.port}: {what} failed: {describe_port_error(exc)}. Check the cable, its "
                           "power and that no other program uses the port (a station opens it again by itself).")

    def _waiting(self) -> bytes:
        try:
            n = self._serial.in_waiting
            return bytes(self._serial.read(n)) if n else b""
        except PORT_ERRORS as exc:
            raise self._io_error("reading", exc) from exc

    def _until_quiet(self, quiet_s: float) -> tuple[int, bool]:
        """Read and discard until nothing came for ``quiet_s``; ``(bytes discarded, quiet)``. Not quiet
        after ``STREAMING_S`` (plus ``quiet_s``) means the port keeps sending unasked."""
        discarded = 0
        start = last = time.monotonic()
        while True:
            got = self._waiting()
            now = time.monotonic()
            if got:
                discarded += len(got)
                last = now
            elif now - last >= quiet_s:
                return discarded, True
            if now - start >= STREAMING_S + quiet_s:
                return discarded, False
            time.sleep(_POLL_S)  # the port has no "wait for silence" call: look again shortly

    def _resync(self, why: str) -> None:
        try:
            self._serial.reset_input_buffer()
        except PORT_ERRORS as exc:
            raise self._io_error("clearing the input", exc) from exc
        discarded, quiet = self._until_quiet(self.quiet_s)
        self.stale_bytes += discarded
        if not quiet:
            raise NotAMaestroError(
                f"port {self.port} keeps sending data nobody asked for ({discarded} bytes in "
                f"{STREAMING_S + self.quiet_s:.2g} s): this is not a Maestro, which only answers queries. Is it an "
                "IMU's port? Give the Maestro's command port (the first of its two ports, e.g. /dev/ttyACM0).")
        if discarded:
            log.warning("Maestro on %s: %d stale byte(s) discarded (%s)", self.port, discarded, why)
        self._synced = True
        self._verify_next = True

    def _write(self, data: bytes, command: int) -> None:
        try:
            self._serial.write(data)
        except PORT_ERRORS as exc:
            raise self._io_error(f"sending {p.COMMAND_NAMES[command]}", exc) from exc

    def _read(self, n: int) -> bytes:
        try:
            return bytes(self._serial.read(n))
        except PORT_ERRORS as exc:
            raise self._io_error("reading an answer", exc) from exc

    def _settle_owed(self, name: str) -> None:
        """Wait for the answers a given-up question may still get, so that none arrives while ``name`` waits
        for its own; past the deadline they count as lost (the resync that follows checks the line)."""
        if not self._owed:
            return
        owed, self._owed = self._owed, 0
        came = 0
        while came < owed and time.monotonic() < self._owed_until:
            got = self._waiting()
            if got:
                came += len(got)
            else:
                time.sleep(_POLL_S)  # the port has no "wait for n bytes until t" call: look again shortly
        self.stale_bytes += came
        if came:
            log.warning("Maestro on %s: %d byte(s) of late answers to a question given up discarded before %s",
                        self.port, came, name)

    def _unanswered(self, name: str, n: int, askings: int, heard: int) -> DeviceError:
        """The error of a question that got no answer in time however often it was asked."""
        if heard >= n:
            return DeviceError(
                f"Maestro on {self.port} gave no {name} answer within {self.timeout_s:g} s of the question, asked "
                f"{askings} times: the Maestro answered late {heard // n} time(s) (after the timeout, so those "
                "answers were discarded). Check the USB link (cable, hub, a busy host) or raise timeout_s in the "
                "station file's [maestro].")
        what = "no Maestro answers on this port" if not heard else "an incomplete answer"
        return DeviceError(
            f"Maestro on {self.port} gave {heard} of {n} reply bytes to {name} within {self.timeout_s:g} s, asked "
            f"{askings} times: {what}. Check the cable and power, that this is the Maestro's command port, its "
            "serial mode (USB Dual Port) and device number.")

    def _query(self, data: bytes, command: int) -> bytes:
        n = p.REPLY_BYTES[command]
        name = p.COMMAND_NAMES[command]
        with self._lock:
            self._settle_owed(name)
            if not self._synced:
                self._resync(f"after a failed query, before {name}")
            stale = self._waiting()  # a Maestro never talks unasked: this cannot be the answer
            if stale:
                self.stale_bytes += len(stale)
                self._synced = False
                self._resync(f"{len(stale)} byte(s) waiting before {name}")
            owed = 0  # bytes still to come of the answers to this question's earlier askings: they come first
            heard = 0  # bytes that came, but not as an answer in time
            late = 0  # askings not answered in time
            too_long: DeviceError | None = None  # the last asking's answer had bytes behind it
            askings = self.retries + 1
            for asking in range(1, askings + 1):
                self._write(data, command)
                t0 = time.monotonic()
                got = self._read(owed + n)
                if len(got) < owed + n:
                    late += 1
                    heard += len(got)
                    owed += n - len(got)
                    too_long = None
                    continue
                reply = got[owed:]
                # nothing may follow an answer; right after a retry or a resync, wait a little to be sure
                doubtful = self._verify_next or asking > 1
                extra = self._until_quiet(self.quiet_s)[0] if doubtful else len(self._waiting())
                if extra:
                    self.stale_bytes += len(got) + extra
                    too_long = DeviceError(
                        f"Maestro on {self.port} sent more bytes than the {n} of a {name} answer ({n + extra} in "
                        f"{time.monotonic() - t0:.2g} s, asked {asking} times), e.g. a late answer to an earlier query "
                        "with it; all were discarded and the driver resynchronises. If this repeats, another device "
                        "sends on this port.")
                    self._resync(f"bytes behind a {name} answer")
                    owed = 0  # the line was quiet: nothing more is coming
                    continue
                self.stale_bytes += heard + owed
                if late:
                    self.late_answers += late
                    log.warning("Maestro on %s: %s answered late %d time(s), %d late byte(s) discarded; the answer "
                                "to asking %d of %d taken", self.port, name, late, heard + owed, asking, askings)
                self._verify_next = False
                return reply
            self._synced = False  # the next query waits for quiet, and checks its answer
            self.stale_bytes += heard
            if too_long is not None:
                raise too_long
            if heard:
                # a Maestro answering late may still answer: the next question waits for it before it asks. One
                # silent all along is more likely gone; waiting would only double the time each query takes to
                # say so, and the resync's quiet check covers a burst arriving after all
                self._owed, self._owed_until = owed, time.monotonic() + askings * self.timeout_s
            raise self._unanswered(name, n, askings, heard)

    def _send(self, data: bytes, command: int) -> None:
        with self._lock:
            self._write(data, command)

    # -- commands ------------------------------------------------------------------------------------
    def probe(self) -> None:
        """Check that a Maestro answers on the port (Get Moving State, which changes nothing; asked again up to
        ``retries`` times like every query); ``DeviceError`` saying what answers instead, if anything."""
        self.get_moving_state()

    def set_target(self, channel: int, target_qus: int) -> None:
        self._send(p.set_target(channel, target_qus, self.device), p.SET_TARGET)

    def set_speed(self, channel: int, speed: int) -> None:
        self._send(p.set_speed(channel, speed, self.device), p.SET_SPEED)

    def set_acceleration(self, channel: int, acceleration: int) -> None:
        self._send(p.set_acceleration(channel, acceleration, self.device), p.SET_ACCELERATION)

    def get_position(self, channel: int) -> int:
        value = p.decode_u16(self._query(p.get_position(channel, self.device), p.GET_POSITION))
        if value > MAX_POSITION_QUS:
            with self._lock:
                self._synced = False
            raise NotAMaestroError(
                f"port {self.port} answered Get Position of channel {channel} with {value}, more than a Maestro's "
                f"{MAX_POSITION_QUS} quarter-us: this is not a Maestro (or not its command port).")
        return value

    def get_moving_state(self) -> bool:
        """Reported only; it can say 0 while servos still move on the Micro Maestro, so nothing relies on it."""
        value = self._query(p.get_moving_state(self.device), p.GET_MOVING_STATE)[0]
        if value > 1:
            with self._lock:
                self._synced = False
            raise NotAMaestroError(
                f"port {self.port} answered Get Moving State with {value:#04x} where a Maestro says 0 or 1: this is "
                "not a Maestro (or not its command port). Is it an IMU's port?")
        return value != 0

    def get_errors(self) -> list[str]:
        """The error bits as names; reading clears them on the device."""
        return p.decode_errors(p.decode_u16(self._query(p.get_errors(self.device), p.GET_ERRORS)))

    def go_home(self) -> None:
        self._send(p.go_home(self.device), p.GO_HOME)

    def close(self) -> None:
        close_port(self._serial)
