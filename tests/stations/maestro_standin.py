"""A Maestro stand-in for driver tests: parses the real bytes (the simulator's parser), answers in order,
and can answer one Get Position late, the way a busy Maestro or a stalled USB link does.

Servo outputs jump to their targets (no physics): these tests are about bytes, not motion.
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
    test calls ``release()``."""

    def __init__(self, late_query: int | None = None, release_on_next: bool = True, extra_bytes: bytes = b"",
                 device: int = p.DEFAULT_DEVICE) -> None:
        self.parser = MaestroParser()
        self.positions: dict[int, int] = {}
        self.late_query = late_query
        self.release_on_next = release_on_next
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
                    self.positions[args[0]] = args[1] | (args[2] << 7)
                elif cmd == p.GO_HOME:
                    self.positions = {ch: HOME_QUS for ch in self.positions}
                elif cmd in p.REPLY_BYTES:
                    self._answer(cmd, args)

    def _answer(self, cmd: int, args: bytes) -> None:
        self.queries += 1
        if cmd == p.GET_POSITION:
            pos = self.positions.get(args[0], HOME_QUS)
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
        if self.held and self.release_on_next:
            self._out += self.held  # the answer owed first, then this one
            self.held = b""
        if index == self.late_query:
            self.held = reply
            self.held_once.set()
        else:
            self._out += reply

    def read_available(self) -> bytes:
        with self._lock:
            data = bytes(self._out)
            self._out.clear()
            if data:
                self.delivered.set()
            return data


class StreamingImu:
    """A device that prints sample lines at ``rate_hz`` whatever it is sent, as an IMU on the wrong port
    does; it stops after ``max_lines`` so an unread pty never fills up."""

    def __init__(self, rate_hz: float = 256.0, max_lines: int = 5000) -> None:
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
