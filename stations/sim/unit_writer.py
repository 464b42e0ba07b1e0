"""The simulated product's writer entry point (``shared/products/sim-imu.toml`` ``[writer]``): the
parameters into the simulated unit's calibration register (``stations.sim.calregister``)."""

from __future__ import annotations

from shared.errors import LinecalError
from shared.wire.results import UnitParameters
from stations.sim.calregister import Err, encode_raw, encode_write, parse_reply
from stations.writer import UnitPort


def write_calibration(port: UnitPort, serial: str, parameters: UnitParameters, timeout_s: float) -> str:
    """Send ``$CAL,W`` and wait up to ``timeout_s`` (real seconds) for the unit's ``$CAL,OK`` or ``$CAL,ERR``."""
    port.send(encode_write(parameters))
    line = port.reply(b"$CAL,", timeout_s)
    if line is None:
        raise LinecalError(f"unit {serial} on {port.port} did not answer the calibration write within "
                           f"{timeout_s:g} s (expected $CAL,OK or $CAL,ERR); check the unit is powered and its "
                           "firmware has the calibration register, or raise the product's [writer] timeout_s")
    reply = parse_reply(line)
    if isinstance(reply, Err):
        raise LinecalError(f"unit {serial} on {port.port} refused the calibration write ({reply.reason}); the "
                           "register is unchanged, write it again")
    return f"linecal simulated register, first calibrated sample {reply.first_seq}"


def raw_output(port: UnitPort, serial: str, timeout_s: float) -> str:
    """Send ``$CAL,RAW`` (the unit streams raw counts again, its register kept) and wait for ``$CAL,OK``."""
    port.send(encode_raw())
    line = port.reply(b"$CAL,", timeout_s)
    if line is None:
        raise LinecalError(f"unit {serial} on {port.port} did not answer $CAL,RAW within {timeout_s:g} s; check the "
                           "unit is powered and its firmware has the calibration register")
    reply = parse_reply(line)
    if isinstance(reply, Err):
        raise LinecalError(f"unit {serial} on {port.port} refused $CAL,RAW ({reply.reason})")
    return f"raw output from sample {reply.first_seq}"
