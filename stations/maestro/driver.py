"""The Maestro over a serial port (pyserial URL: ``/dev/ttyACM0``, a pty path, ``linecalsim://...``)."""

from __future__ import annotations

import threading
from typing import Protocol

import serial

from shared.errors import DeviceError
from stations.maestro import protocol as p
from stations.serialport import open_port


class ServoController(Protocol):
    """What the gimbal needs from a servo controller."""

    def set_target(self, channel: int, target_qus: int) -> None: ...
    def set_speed(self, channel: int, speed: int) -> None: ...
    def set_acceleration(self, channel: int, acceleration: int) -> None: ...
    def get_position(self, channel: int) -> int: ...
    def get_errors(self) -> list[str]: ...
    def go_home(self) -> None: ...
    def close(self) -> None: ...


class MaestroDriver:
    """Compact protocol, or the Pololu protocol when ``device`` is given. Thread-safe: one command and its
    reply at a time. Every read has a timeout; a short reply raises ``DeviceError`` naming port and command."""

    def __init__(self, port: str, *, device: int | None = None, baudrate: int = 115200,
                 timeout_s: float = 0.2) -> None:
        self.port = port
        self.device = device
        self._lock = threading.Lock()
        self._serial = open_port(port, baudrate=baudrate, timeout_s=timeout_s, what="Maestro")

    def _write(self, data: bytes, command: int) -> None:
        try:
            self._serial.write(data)
        except serial.SerialException as exc:
            raise DeviceError(f"Maestro on {self.port}: {p.COMMAND_NAMES[command]} could not be sent: {exc}") \
                from exc

    def _query(self, data: bytes, command: int) -> bytes:
        n = p.REPLY_BYTES[command]
        with self._lock:
            self._write(data, command)
            try:
                reply = self._serial.read(n)
            except serial.SerialException as exc:
                raise DeviceError(f"Maestro on {self.port}: reading the {p.COMMAND_NAMES[command]} reply "
                                  f"failed: {exc}") from exc
        if len(reply) != n:
            raise DeviceError(
                f"Maestro on {self.port} gave {len(reply)} of {n} reply bytes to {p.COMMAND_NAMES[command]} "
                f"within {self._serial.timeout} s; expected an answer. Check the cable and power, that this "
                "is the Maestro's command port, and its serial mode (USB Dual Port) and device number."
            )
        return bytes(reply)

    def _send(self, data: bytes, command: int) -> None:
        with self._lock:
            self._write(data, command)

    def set_target(self, channel: int, target_qus: int) -> None:
        self._send(p.set_target(channel, target_qus, self.device), p.SET_TARGET)

    def set_speed(self, channel: int, speed: int) -> None:
        self._send(p.set_speed(channel, speed, self.device), p.SET_SPEED)

    def set_acceleration(self, channel: int, acceleration: int) -> None:
        self._send(p.set_acceleration(channel, acceleration, self.device), p.SET_ACCELERATION)

    def get_position(self, channel: int) -> int:
        return p.decode_u16(self._query(p.get_position(channel, self.device), p.GET_POSITION))

    def get_moving_state(self) -> bool:
        """Reported only; it can say 0 while servos still move on the Micro Maestro, so nothing relies on it."""
        return self._query(p.get_moving_state(self.device), p.GET_MOVING_STATE)[0] != 0

    def get_errors(self) -> list[str]:
        """The error bits as names; reading clears them on the device."""
        return p.decode_errors(p.decode_u16(self._query(p.get_errors(self.device), p.GET_ERRORS)))

    def go_home(self) -> None:
        self._send(p.go_home(self.device), p.GO_HOME)

    def close(self) -> None:
        self._serial.close()
