"""Synthetic datasets with a known answer: raw counts made from a chosen gain and bias."""

from __future__ import annotations

import numpy as np
import pytest

from services.calibration.field import pose_bucket
from shared.sensor_model import FloatArray, GainModel


def grid_directions() -> FloatArray:
    """Field directions of the report's grid: roll -180:45:180, tilt -90:45:90 (45 poses)."""
    dirs = []
    for roll in np.radians(np.arange(-180, 181, 45)):
        for tilt in np.radians(np.arange(-90, 91, 45)):
            dirs.append([np.sin(tilt), -np.sin(roll) * np.cos(tilt), np.cos(roll) * np.cos(tilt)])
    return np.asarray(dirs)


def static_raw(rng: np.random.Generator, K: FloatArray, b: FloatArray, m: float, n: int | None = None,
               noise_counts: float = 2.0) -> FloatArray:
    """Raw counts u with K u - b = m d for directions d (the grid, or n random ones), plus noise."""
    if n is None:
        d = grid_directions()
    else:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
    u = np.linalg.solve(K, (m * d + b).T).T
    return np.asarray(u + rng.normal(scale=noise_counts, size=u.shape), dtype=float)


def field_solver_group(model: GainModel, poses: int) -> pytest.MarkDecorator:
    """The xdist group of the tests that fit hundreds of units on the session's field solver of this shape (the
    Monte-Carlo cases, the routine comparisons, the budget terms' spreads): its stacked batch of 8 units takes
    seconds to build, so they run on one worker and it is built there once."""
    return pytest.mark.xdist_group(f"field-solver-{model.value}-{pose_bucket(poses)}")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20100920)


def _about(axis: int, deg: float) -> FloatArray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


GRAVITY_WORLD = np.array([0.0, 0.0, 9.81])
FIELD_WORLD = np.array([np.cos(np.radians(70.0)), 0.0, -np.sin(np.radians(70.0))])
ACCEL_K = np.diag([5.9e-4, 6.1e-4, 6.0e-4])
ACCEL_B = np.array([0.2, -0.15, 0.3])
MAG_K = np.diag([1.9e-3, 1.85e-3, 1.88e-3])
MAG_B = np.array([0.3, -0.25, 0.1])
GYRO_K = np.diag([0.0152, 0.0155, 0.0150])
PERIOD_S = 1 / 256


def turning_unit(rng: np.random.Generator, axis: int, angle_deg: float, n: int = 600,
                 start: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """A unit turned by ``angle_deg`` about its own ``axis``: gyro rows (n + 2, 3) and accelerometer plus
    magnetometer rows (n + 2, 6), raw counts, the first and last rows the still means; the world's gravity
    and field are fixed (70 deg inclination), the sensor starts in orientation ``start`` (sensor -> world)."""
    R0 = np.eye(3) if start is None else start
    t = np.arange(n) / (n - 1)
    profile = np.sin(np.pi * t) ** 2
    rate = profile * angle_deg / (profile.sum() * PERIOD_S)
    theta = np.concatenate([[0.0], np.cumsum(rate) * PERIOD_S])  # angle at each sample's end
    gyro = np.zeros((n, 3))
    gyro[:, axis] = rate
    bias = np.array([120.0, -80.0, 40.0])
    gyro_raw = np.vstack([bias, np.linalg.solve(GYRO_K, gyro.T).T + bias + rng.normal(scale=5, size=(n, 3)), bias])
    rows = []
    for th in np.concatenate([[0.0], theta[1:], [theta[-1]]]):
        Rt = (R0 @ _about(axis, th)).T
        acc = np.linalg.solve(ACCEL_K, Rt @ GRAVITY_WORLD + ACCEL_B)
        mag = np.linalg.solve(MAG_K, Rt @ FIELD_WORLD + MAG_B)
        rows.append(np.r_[acc, mag])
    fields = np.asarray(rows)
    noise = np.r_[np.full(3, 50.0), np.full(3, 3.0)]
    fields[1:-1] += rng.normal(size=(n, 6)) * noise
    return np.asarray(gyro_raw, dtype=float), fields
