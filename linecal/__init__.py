"""linecal: production-line IMU calibration on motorised gimbals."""

from shared.version import __version__

__all__ = ["__version__"]
