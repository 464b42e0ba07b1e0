"""An IMU on a serial port: the stream's decoder on one side, the device's commands on the other.

The reader thread reads while the agent's thread sends commands (a calibration writer): one port call at a
time. What the bytes mean is the decoder's (``line`` or ``framed``), a pure function of the bytes fed.
"""

from __future__ import annotations

import threading
from typing import Protocol

from stations.imu.base import AdapterStats, RawBlock, ReplyStore
from stations.serialport import close_port, open_port, port_errors, read_waiting


class StreamDecoder(Protocol):
    stats: AdapterStats
    replies: ReplyStore

    def feed(self, data: bytes) -> RawBlock: ...


class SerialImu:
    """The port half of ``LineImu`` and ``FramedImu``: ``read_available``, ``send``, ``take_replies``."""

    def __init__(self, port: str, decoder: StreamDecoder, rate_hz: float, baudrate: int, timeout_s: float) -> None:
        self.port = port
        self.rate_hz = rate_hz
        self._decoder = decoder
        self.stats = decoder.stats
        self._io = threading.Lock()
        self._serial = open_port(port, baudrate=baudrate, timeout_s=timeout_s, what="IMU")

    def read_available(self) -> RawBlock:
        with self._io:
            return self._decoder.feed(read_waiting(self._serial, self.port))

    def send(self, data: bytes) -> None:
        with self._io, port_errors("IMU", self.port, "writing"):
            self._serial.write(data)

    def take_replies(self) -> list[bytes]:
        return self._decoder.replies.take()

    def close(self) -> None:
        close_port(self._serial)
