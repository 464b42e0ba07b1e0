"""Synthetic datasets with a known answer: raw counts made from a chosen gain and bias."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sensor_model import FloatArray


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


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20100920)
