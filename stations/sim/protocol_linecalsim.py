"""pyserial URL handler ``linecalsim://<world>/<device>``: a serial port onto a simulated device."""

from __future__ import annotations

import time
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, Timeout

from stations.sim.world import SimDevice, lookup

_POLL_S = 0.001


class Serial(SerialBase):  # type: ignore[misc]
    """The same surface as pyserial's own ``loop://`` handler."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._device: SimDevice | None = None
        self._rx = bytearray()
        self.is_open: bool = False
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        if self.is_open:
            raise SerialException("port already open")
        self._device = self.from_url(self.portstr)
        self.is_open = True

    def from_url(self, url: str) -> SimDevice:
        rest = url.split("://", 1)[-1]
        world, _, device = rest.partition("/")
        try:
            return lookup(world, device)
        except KeyError as exc:
            raise SerialException(f"{url}: {exc.args[0]}") from None

    def close(self) -> None:
        self.is_open = False
        self._device = None

    def _reconfigure_port(self) -> None:
        """Baud rate and framing mean nothing to a simulated device."""

    def _pull(self) -> None:
        if self._device is None:
            raise PortNotOpenError()
        self._rx += self._device.read_available()

    @property
    def in_waiting(self) -> int:
        self._pull()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        timeout = Timeout(self._timeout)
        while True:
            self._pull()
            if len(self._rx) >= size or timeout.expired():
                break
            time.sleep(_POLL_S)  # a device thread would block here; this one is polled
        data = bytes(self._rx[:size])
        del self._rx[:size]
        return data

    def write(self, data: bytes) -> int:
        if self._device is None:
            raise PortNotOpenError()
        self._device.write(bytes(data))
        return len(data)

    def reset_input_buffer(self) -> None:
        self._pull()
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        pass

    @property
    def out_waiting(self) -> int:
        return 0

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
