"""Opening a serial port by URL; the simulator's ``linecalsim://`` scheme is one more pyserial handler."""

from __future__ import annotations

import serial

from shared.errors import DeviceError

#: The package holding ``protocol_linecalsim``: pyserial finds URL handlers by package name.
_SIM_HANDLERS = "stations.sim"


def open_port(url: str, *, baudrate: int, timeout_s: float, what: str) -> serial.SerialBase:
    if _SIM_HANDLERS not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(_SIM_HANDLERS)
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s, write_timeout=timeout_s)
    except (serial.SerialException, ValueError) as exc:
        raise DeviceError(
            f"cannot open the {what} port {url!r}: {exc}. Check the device is plugged in, the path (or URL) is "
            "right and this user may use it (the dialout group)."
        ) from exc


def read_waiting(port: serial.SerialBase, url: str) -> bytes:
    """Everything the port has buffered, without waiting; a failing port is a DeviceError."""
    try:
        waiting = port.in_waiting
        return bytes(port.read(waiting)) if waiting else b""
    except serial.SerialException as exc:
        raise DeviceError(f"IMU on {url} stopped answering: {exc}") from exc
