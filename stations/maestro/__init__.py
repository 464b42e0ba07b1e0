"""Pololu Maestro servo controller: byte protocol (pure functions) and the serial driver."""

from stations.maestro.driver import MaestroDriver, ServoController
from stations.maestro.protocol import ERROR_BITS, decode_errors

__all__ = ["ERROR_BITS", "MaestroDriver", "ServoController", "decode_errors"]
