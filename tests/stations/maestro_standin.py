"""A Maestro stand-in for driver tests: parses the real bytes (the simulator's parser), answers in order,
and can answer one Get Position late, the way a busy Maestro or a stalled USB link does.

Servo outputs jump to their targets (no physics: these tests are about bytes, not motion), or with
``ramp_polls`` reach them over that many Get Positions, so a move polls more than once.
"""

from __future__ import annotations

import threading
import time

from stations.maestro import protocol as p
from stations.sim.maestro_fake import MaestroParser

HOME_QUS = 6000


class StandInMaestro:
    """``late_query``: index of the Get Position whose answer is held back. The held answer goes out in
    front of the answer to the next query (``release_on_next``, in order as a real Maestro) or when the
    test calls ``release()``; with ``late_s`` it goes out that long after its query instead, and every
    answer asked for meanwhile waits behind it (a stalled link delivers in order, all at once)."""

    def __init__(self, late_query: int | None = None, release_on_next: bool = True, extra_bytes: bytes = b"",
                 device: int = p.DEFAULT_DEVICE, late_s: float | None = None, ramp_polls: int = 0) -> None:
        self.parser = MaestroParser()
        self.positions: dict[int, int] = {}
        self.late_query = late_query
        self.release_on_next = release_on_next and late_s is None
        self.late_s = late_s
        self.ramp_polls = ramp_polls
        self._ramps: dict[int, tuple[int, int]] = {}  # channel: (target, Get Positions left until it is reached)
        self._held_at = 0.0
        self.late_delivered = threading.Event()  # the late answer went out (``late_s``)
        self.extra_bytes = extra_bytes  # appended to every answer (a device that says more than asked)
        self.device = device
        self.answering = True
        self.queries = 0
        self.get_positions = 0
        self.held = b""
        self.held_once = threading.Event()
        self.delivered = threading.Event()  # everything released so far was handed to the port
        self._out = bytearray()
        self._lock = threading.Lock()

    def release(self) -> None:
        with self._lock:
            self.delivered.clear()
            self._out += self.held
            self.held = b""

    def write(self, data: bytes) -> None:
        with self._lock:
            for cmd, args, device in self.parser.feed(data):
                if not self.answering or (device is not None and device != self.device):
                    continue
                if cmd == p.SET_TARGET:
                    target = args[1] | (args[2] << 7)
                    if self.ramp_polls:
                        self._ramps[args[0]] = (target, self.ramp_polls)
                    else:
                        self.positions[args[0]] = target
                elif cmd == p.GO_HOME:
                    self._ramps.clear()
                    self.positions = {ch: HOME_QUS for ch in self.positions}
                elif cmd in p.REPLY_BYTES:
                    self._answer(cmd, args)

    def _answer(self, cmd: int, args: bytes) -> None:
        self.queries += 1
        if cmd == p.GET_POSITION:
            pos = self._step(args[0])
            reply = bytes((pos & 0xFF, pos >> 8))
            index = self.get_positions
            self.get_positions += 1
        elif cmd == p.GET_MOVING_STATE:
            reply, index = b"\x00", -1
        else:
            err = self.parser.errors
            self.parser.errors = 0
            reply, index = bytes((err & 0xFF, err >> 8)), -1
        reply += self.extra_bytes
        if self.held and self.late_s is not None:
            self.held += reply  # stalled: this answer waits behind the late one
            return
        if self.held and self.release_on_next:
            self._out += self.held  # the answer owed first, then this one
            self.held = b""
        if index == self.late_query:
            self.held = reply
            self._held_at = time.monotonic()
            self.held_once.set()
        else:
            self._out += reply

    def _step(self, channel: int) -> int:
        """The output of ``channel`` now: one step further along its ramp to the target, if it has one."""
        pos = self.positions.get(channel, HOME_QUS)
        if channel in self._ramps:
            target, left = self._ramps.pop(channel)
            pos += (target - pos) // left  # the last step lands on the target
            if left > 1:
                self._ramps[channel] = (target, left - 1)
            self.positions[channel] = pos
        return pos

    def read_available(self) -> bytes:
        with self._lock:
            if self.held and self.late_s is not None and time.monotonic() - self._held_at >= self.late_s:
                self._out += self.held
                self.held = b""
                self.late_delivered.set()
            data = bytes(self._out)
            self._out.clear()
            if data:
                self.delivered.set()
            return data


class StreamingImu:
    """A device that prints sample lines at ``rate_hz`` whatever it is sent, as an IMU on the wrong port
    does; it stops after ``max_lines`` (about 2.5 min) so an unread pty does not fill for ever. Not sooner: a
    test that reaches the port late on a loaded machine must still find it streaming."""

    def __init__(self, rate_hz: float = 256.0, max_lines: int = 40_000) -> None:
        self.rate_hz = rate_hz
        self.max_lines = max_lines
        self.seq = 0
        self._t0 = time.monotonic()

    def write(self, data: bytes) -> None:
        pass

    def read_available(self) -> bytes:
        due = min(int((time.monotonic() - self._t0) * self.rate_hz), self.max_lines)
        lines = [f"S,{s},100,-200,16384,5,-6,7,300,-400,500\n" for s in range(self.seq, due)]
        self.seq = max(self.seq, due)
        return "".join(lines).encode()
