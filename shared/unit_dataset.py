"""One unit's calibration datasets as the report defines them, and their CSV files.

- static poses: the mean raw accelerometer and magnetometer counts at each orientation (``accelMagData.csv``)
- one rotation per gyro axis: stationary mean, the samples logged during the rotation, stationary mean
  (``gyroXData.csv``, ``gyroYData.csv``, ``gyroZData.csv``), with the accelerometer and magnetometer
  columns of the same rows (the rotation cross-check) and ``n_averaged``, the samples behind each row;
  ``t_s`` runs at eq. 7's period (measured against the station's clock where it was)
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
    #: Eq. 7's ``T``: the period measured against the station's clock where it was, else the configured one.
    period_s: float
    noise_sd: FloatArray  # (3,) sd of the raw rate on the stationary samples
    #: Raw accelerometer and magnetometer counts of the same rows (n + 1, 6), for the rotation cross-check.
    field_raw: FloatArray | None = None
    #: Samples averaged into the first and last rows.
    still_counts: tuple[int, int] | None = None
    period_sd_s: float = 0.0
    #: Raw sd per axis of the accelerometer and magnetometer columns (2, 6) in the still windows before and
    #: after: the noise of the first and last rows' field means (the measured turn's uncertainty).
    field_still_sd: FloatArray | None = None


@dataclass(frozen=True)
class Stillness:
    """Raw-count statistics of one static pose or still window, to show the unit was still."""

    segment: int
    kind: str  # "static", "still_before", "still_after"
    mid_seq: float  # middle sample number, for trends over the run
    gyro_mean: FloatArray  # (3,)
    gyro_sd: FloatArray  # (3,)
    accel_sd: FloatArray  # (3,)
    samples: int = 0


@dataclass(frozen=True)
class SegmentTime:
    """One segment's duration from its sample count, and what the station expected."""

    segment: int
    kind: str
    samples: int
    expected_s: float | None


@dataclass(frozen=True)
class Timing:
    """The run's clock evidence for one slot: the configured sample period, the period measured from the
    device's sequence numbers against the station's clock (None when the station sent no clock marks)."""

    nominal_period_s: float
    measured_period_s: float | None = None
    measured_sd_s: float | None = None
    marks: int = 0
    segments: tuple[SegmentTime, ...] = ()

    @property
    def period_s(self) -> float:
        return self.measured_period_s if self.measured_period_s is not None else self.nominal_period_s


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
    #: The sensor's mounting on the gimbal as the station is configured (fixed-axis angles x, y, z, deg).
    mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stillness: tuple[Stillness, ...] = ()
    timing: Timing | None = None
    #: Whether the device numbers its samples (None: not known).
    counter: bool | None = None
    #: Per static pose, the raw sd per axis of the samples behind each mean (N, 3) and their count (N,):
    #: the measured noise of every mean (None: not known, e.g. a dataset read from files).
    accel_pose_sd: FloatArray | None = None
    mag_pose_sd: FloatArray | None = None
    pose_counts: FloatArray | None = None

    def files(self) -> dict[str, str]:
        """The report's dataset files: name -> CSV text."""
        out = {ACCEL_MAG_FILE: format_csv({
            "pan_deg": self.poses_deg[:, 0], "roll_deg": self.poses_deg[:, 1], "tilt_deg": self.poses_deg[:, 2],
            "ax": self.accel[:, 0], "ay": self.accel[:, 1], "az": self.accel[:, 2],
            "mx": self.mag[:, 0], "my": self.mag[:, 1], "mz": self.mag[:, 2],
        })}
        for axis, g in sorted(self.gyro.items()):
            t = np.arange(len(g.raw)) * g.period_s
            cols = {"t_s": t, "gx": g.raw[:, 0], "gy": g.raw[:, 1], "gz": g.raw[:, 2]}
            if g.field_raw is not None:
                cols.update({name: g.field_raw[:, i] for i, name in enumerate(("ax", "ay", "az", "mx", "my", "mz"))})
            if g.still_counts is not None:
                n = np.ones(len(g.raw))
                n[0], n[-1] = g.still_counts
                cols["n_averaged"] = n
            cols["target_deg"] = np.full(len(g.raw), g.angle_deg)
            out[GYRO_FILES[axis]] = format_csv(cols)
        return out
