"""One unit's calibration datasets as the report defines them, and their CSV files.

- static poses: the mean raw accelerometer and magnetometer counts at each orientation (``accelMagData.csv``)
- one rotation per gyro axis: stationary mean, the samples logged during the rotation, stationary mean
  (``gyroXData.csv``, ``gyroYData.csv``, ``gyroZData.csv``)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.datasets import ACCEL_MAG_FILE, GYRO_FILES, format_csv
from shared.sensor_model import FloatArray, SensorKind


@dataclass(frozen=True)
class GyroDataset:
    axis: int
    raw: FloatArray  # (n + 1, 3): first and last rows are the stationary means
    angle_deg: float
    period_s: float
    noise_sd: FloatArray  # (3,) sd of the raw rate on the stationary samples


@dataclass(frozen=True)
class UnitDataset:
    unit_serial: str
    slot: int
    poses_deg: FloatArray  # (N, 3) pan, roll, tilt
    accel: FloatArray  # (N, 3) mean raw counts
    mag: FloatArray  # (N, 3)
    gyro: dict[int, GyroDataset]
    rate_hz: float
    ranges: dict[SensorKind, tuple[int, int] | None]
    #: Sensors that cannot be fitted from these data, with the reason (e.g. saturated at a pose).
    problems: dict[SensorKind, str] = field(default_factory=dict)

    def files(self) -> dict[str, str]:
        """The report's dataset files: name -> CSV text."""
        out = {ACCEL_MAG_FILE: format_csv({
            "pan_deg": self.poses_deg[:, 0], "roll_deg": self.poses_deg[:, 1], "tilt_deg": self.poses_deg[:, 2],
            "ax": self.accel[:, 0], "ay": self.accel[:, 1], "az": self.accel[:, 2],
            "mx": self.mag[:, 0], "my": self.mag[:, 1], "mz": self.mag[:, 2],
        })}
        for axis, g in sorted(self.gyro.items()):
            t = np.arange(len(g.raw)) * g.period_s
            out[GYRO_FILES[axis]] = format_csv({"t_s": t, "gx": g.raw[:, 0], "gy": g.raw[:, 1], "gz": g.raw[:, 2],
                                                "target_deg": np.full(len(g.raw), g.angle_deg)})
        return out
