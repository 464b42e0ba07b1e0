"""The one exception root of linecal.

Every error a user can see derives from :class:`LinecalError`; lower-level exceptions (serial, Zenoh,
CasADi) are translated at the boundary with ``raise ... from exc`` so the message says what happened,
what was expected and how to fix it.
"""


class LinecalError(Exception):
    """Root of every linecal error."""


class ConfigError(LinecalError):
    """A configuration file or option is invalid."""


class DataError(LinecalError):
    """Input data cannot be used (malformed file, NaN samples, unsupported format)."""


class FitRefusedError(DataError):
    """A dataset cannot give a trustworthy calibration; the message says why and what to change."""


class SolverError(LinecalError):
    """The numerical solver failed to converge or could not be built."""


class DeviceError(LinecalError):
    """A device (servo controller, IMU) did not answer as expected."""


class BusError(LinecalError):
    """The Zenoh bus could not be opened or used."""
