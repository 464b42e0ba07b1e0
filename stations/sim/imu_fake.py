"""A fake IMU: raw counts that follow the simulated gimbal's true orientation, as lines or frames.

Per sample: the specific force of gravity, the Earth field (magnitude and inclination) and the body
rate, each through the unit's true ``u = K^-1 (c + b)`` (eq. 1 inverted) with white noise, gyro bias
drift, quantisation to integers and saturation at the ADC rails. Samples are made when they are read,
for every sample period that has passed on the clock, so no thread is needed.
"""

from __future__ import annotations

import threading

import numpy as np

from shared.kinematics import mounting_matrix
from stations.imu.framed import encode_frame
from stations.imu.line import VALUE_COLUMNS, LineFormat
from stations.sim.physics import GimbalPhysics
from stations.sim.truth import Environment, UnitTruth


def _rot(axis: int, deg: np.ndarray) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    R = np.zeros((len(deg), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, axis, axis] = 1
    R[:, i, i] = c
    R[:, j, j] = c
    R[:, i, j] = -s
    R[:, j, i] = s
    return R


class FakeImu:
    def __init__(self, physics: GimbalPhysics, truth: UnitTruth, env: Environment, *, seed: int,
                 mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), output: str = "line",
                 line_format: LineFormat | None = None, garbage_every: int = 0) -> None:
        self.physics = physics
        self.truth = truth
        self.env = env
        self.output = output
        self.fmt = line_format or LineFormat()
        self.garbage_every = garbage_every
        self._rng = np.random.default_rng(seed)
        self._M = mounting_matrix(*mounting_deg)
        self._next: int | None = None  # the device starts streaming when its port is first read
        self._gyro_bias_walk = np.zeros(3)
        self._lock = threading.Lock()
        I = np.radians(env.inclination_deg)
        self._g_world = np.array([0.0, 0.0, env.gravity_mps2])  # specific force of a still sensor: up
        self._B_world = env.field_magnitude * np.array([np.cos(I), 0.0, -np.sin(I)])

    def _samples(self) -> tuple[np.ndarray, np.ndarray]:
        end = self.physics.advance() + 1
        if self._next is None:
            self._next = end - 1
        first, angles, rates = self.physics.window(self._next, end)
        self._next = end
        n = len(angles)
        if n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 9), dtype=np.int64)
        pan, roll, tilt = angles.T
        Rz, Rx, Ry = _rot(2, pan), _rot(0, roll), _rot(1, tilt)
        R = Rz @ Rx @ Ry @ self._M  # sensor -> world
        Rt = np.transpose(R, (0, 2, 1))
        w_world = np.zeros((n, 3))
        w_world[:, 2] = rates[:, 0]
        w_world += np.einsum("nij,nj->ni", Rz, np.column_stack([rates[:, 1], np.zeros(n), np.zeros(n)]))
        w_world += np.einsum("nij,nj->ni", Rz @ Rx, np.column_stack([np.zeros(n), rates[:, 2], np.zeros(n)]))
        t = (first + np.arange(n)) * self.physics.dt
        tr = self.truth
        walk = self._gyro_bias_walk + np.cumsum(
            self._rng.standard_normal((n, 3)) * tr.gyro_random_walk_dps * np.sqrt(self.physics.dt), axis=0)
        self._gyro_bias_walk = walk[-1]
        out = []
        for c, sensor, extra in (
            (Rt @ self._g_world, tr.accel, 0.0),
            (np.einsum("nij,nj->ni", Rt, w_world), tr.gyro, t[:, None] * np.asarray(tr.gyro_drift_dps_per_s) + walk),
            (Rt @ self._B_world, tr.mag, 0.0),
        ):
            noisy = c + sensor.b + extra + self._rng.standard_normal((n, 3)) * sensor.noise_sd
            raw = np.linalg.solve(sensor.K, noisy.T).T
            out.append(np.clip(np.rint(raw), *sensor.range))
        return first + np.arange(n, dtype=np.int64), np.hstack(out).astype(np.int64)

    def _encode(self, seq: np.ndarray, data: np.ndarray) -> bytes:
        parts: list[bytes] = []
        fmt = self.fmt
        for s, row in zip(seq.tolist(), data.tolist(), strict=True):
            if self.garbage_every and s % self.garbage_every == 0:
                parts.append(b"\x00\xffgarbage%%\xa5\x5a\x13\n" if self.output == "line" else b"\xa5\x5a\x01\x02junk")
            if self.output == "framed":
                parts.append(encode_frame(s, row))
            else:
                cells = []
                for name in fmt.columns:
                    if name == "tag":
                        cells.append(fmt.tag or "")
                    elif name == "seq":
                        cells.append(str(s))
                    elif name == "_":
                        cells.append("0")
                    else:
                        cells.append(str(row[VALUE_COLUMNS.index(name)]))
                parts.append((fmt.delimiter.join(cells) + "\n").encode())
        return b"".join(parts)

    def read_available(self) -> bytes:
        with self._lock:
            seq, data = self._samples()
            return self._encode(seq, data) if len(seq) else b""

    def write(self, data: bytes) -> None:
        """Commands to the IMU are accepted and ignored (a streaming device)."""
