"""A fake Maestro: parses the real compact and Pololu protocol bytes and drives the simulated servos."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

from stations.maestro import protocol as p
from stations.sim.physics import GimbalPhysics

#: Data bytes that follow each command byte.
_ARGS = {p.SET_TARGET: 3, p.SET_SPEED: 3, p.SET_ACCELERATION: 3, p.GET_POSITION: 1,
         p.GET_MOVING_STATE: 0, p.GET_ERRORS: 0, p.GO_HOME: 0}
_PROTOCOL_ERROR = 1 << p.ERROR_BITS.index("serial_protocol_error")
#: Commands remembered for tests and inspection: the latest ones only, so a long run stays bounded.
COMMANDS_KEPT = 512


@dataclass
class MaestroParser:
    """Byte stream -> complete commands ``(command, data bytes, device or None)``; pure, no I/O."""

    errors: int = 0
    _pending: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[tuple[int, bytes, int | None]]:
        self._pending.extend(data)
        out: list[tuple[int, bytes, int | None]] = []
        buf = self._pending
        while buf:
            first = buf[0]
            if first == p.POLOLU_START:
                if len(buf) < 3:
                    break
                device, cmd = buf[1], buf[2] | 0x80
                if device > 0x7F or buf[2] > 0x7F or cmd not in _ARGS:
                    self.errors |= _PROTOCOL_ERROR
                    del buf[:1]
                    continue
                n = _ARGS[cmd]
                if len(buf) < 3 + n:
                    break
                args = bytes(buf[3:3 + n])
                del buf[:3 + n]
                if any(b > 0x7F for b in args):
                    self.errors |= _PROTOCOL_ERROR
                    continue
                out.append((cmd, args, device))
            elif first in _ARGS:
                n = _ARGS[first]
                if len(buf) < 1 + n:
                    break
                args = bytes(buf[1:1 + n])
                if any(b > 0x7F for b in args):
                    self.errors |= _PROTOCOL_ERROR
                    del buf[:1]
                    continue
                del buf[:1 + n]
                out.append((first, args, None))
            else:  # a data byte or unknown command where a command byte was expected
                self.errors |= _PROTOCOL_ERROR
                del buf[:1]
        return out


class FakeMaestro:
    """Serial-side behaviour of a Maestro on the simulated gimbal."""

    def __init__(self, physics: GimbalPhysics, device: int = p.DEFAULT_DEVICE) -> None:
        self.physics = physics
        self.device = device
        self.parser = MaestroParser()
        self._out = bytearray()
        self._lock = threading.Lock()
        self.answering = True
        self.commands_seen: deque[tuple[int, bytes]] = deque(maxlen=COMMANDS_KEPT)

    def hang(self) -> None:
        """Stop answering, as a Maestro that lost power or USB does."""
        self.answering = False

    def write(self, data: bytes) -> None:
        if not self.answering:
            return
        with self._lock:
            for cmd, args, device in self.parser.feed(data):
                if device is not None and device != self.device:
                    continue
                self.commands_seen.append((cmd, args))
                self._apply(cmd, args)

    def _apply(self, cmd: int, args: bytes) -> None:
        ph = self.physics
        if cmd in (p.SET_TARGET, p.SET_SPEED, p.SET_ACCELERATION):
            value = args[1] | (args[2] << 7)
            {p.SET_TARGET: ph.set_target, p.SET_SPEED: ph.set_speed,
             p.SET_ACCELERATION: ph.set_acceleration}[cmd](args[0], value)
        elif cmd == p.GET_POSITION:
            pos = ph.position(args[0])
            self._out += bytes((pos & 0xFF, pos >> 8))
        elif cmd == p.GET_MOVING_STATE:
            self._out += bytes((1 if ph.moving() else 0,))
        elif cmd == p.GET_ERRORS:
            err = self.parser.errors
            self.parser.errors = 0
            self._out += bytes((err & 0xFF, err >> 8))
        elif cmd == p.GO_HOME:
            ph.go_home()

    def read_available(self) -> bytes:
        with self._lock:
            data = bytes(self._out)
            self._out.clear()
            return data
