"""A fake IMU: raw counts that follow the simulated gimbal's true orientation, as lines or frames.

The unit samples the gimbal at its own times, ``start + k / (rate (1 + rate_error))`` on the simulation's
clock (its oscillator is off by ``rate_error_ppm``; it reports the nominal rate). Per sample: the
specific force of gravity and the Earth field (magnitude and inclination) at the joint angles of that
instant, and the mean body rate over the sample interval (from the joint angles at both ends, so the
rates integrate to the angle actually turned), each through the unit's true ``u = K^-1 (c + b)`` (eq. 1
inverted) with white noise, gyro bias drift (linear, a warm-up and a random walk), quantisation to
integers and saturation at the ADC rails.

Samples exist for every sample time the simulation has reached, whoever reads them when: each noise
stream (accelerometer, gyroscope, magnetometer, random walk) has its own generator drawn in sample
order and every other figure is computed per sample, so reading in chunks of any size gives the same
samples. No thread is needed.

The unit has a calibration register (``stations.sim.calregister``): a ``$CAL,W`` command written to it
makes every sample from the next one on (after the simulation's present) come out calibrated, ``c = K u -
b`` of its raw counts ``u`` in counts of the fixed output scale; ``$CAL,RAW`` makes it raw again. Its reply
line comes before the next samples it sends.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from shared.kinematics import mounting_matrix
from shared.sensor_model import FloatArray
from stations.imu.framed import encode_frame
from stations.imu.line import VALUE_COLUMNS, LineFormat
from stations.sim.calregister import (
    FRAME_RANGE,
    LINE_RANGE,
    OUTPUT_LSB,
    CalProtocolError,
    Register,
    WriteCommand,
    encode_err,
    encode_ok,
    parse_command,
)
from stations.sim.physics import GimbalPhysics
from stations.sim.truth import Environment, UnitTruth

Vec = tuple[FloatArray, FloatArray, FloatArray]

#: A command line longer than this never ends: the unit drops it.
_MAX_COMMAND_BYTES = 4096


def _unrot_z(deg: FloatArray, v: Vec) -> Vec:
    """``Rz(deg)^T v`` per row, element by element (no BLAS: the same digits for any chunk size)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    x, y, z = v
    return c * x + s * y, c * y - s * x, z


def _unrot_x(deg: FloatArray, v: Vec) -> Vec:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    x, y, z = v
    return x, c * y + s * z, c * z - s * y


def _unrot_y(deg: FloatArray, v: Vec) -> Vec:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    x, y, z = v
    return c * x - s * z, y, s * x + c * z


def _times(M: FloatArray, v: Vec) -> Vec:
    """``M v`` per row for a constant 3x3 ``M``."""
    x, y, z = v
    return (M[0, 0] * x + M[0, 1] * y + M[0, 2] * z, M[1, 0] * x + M[1, 1] * y + M[1, 2] * z,
            M[2, 0] * x + M[2, 1] * y + M[2, 2] * z)


class FakeImu:
    def __init__(self, physics: GimbalPhysics, truth: UnitTruth, env: Environment, *, seed: int, rate_hz: float,
                 start_s: float, first_seq: int = 0, mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 output: str = "line", line_format: LineFormat | None = None, garbage_every: int = 0,
                 corrupt_write: tuple[int, int] | None = None) -> None:
        self.physics = physics
        self.truth = truth
        self.env = env
        self.output = output
        self.fmt = line_format or LineFormat()
        self.garbage_every = garbage_every
        #: Samples per simulated second the unit really makes.
        self.true_rate_hz = rate_hz * (1.0 + truth.rate_error_ppm * 1e-6)
        self.start_s = start_s
        self._period_s = 1.0 / self.true_rate_hz
        self._seq0 = first_seq
        self._k = 0  # index of the next sample to deliver
        accel, gyro, mag, walk = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
        self._noise = {"accel": accel, "gyro": gyro, "mag": mag}
        self._walk_rng = walk
        self._walk = np.zeros(3)
        #: The random walk of the gyro bias at every sample made so far (the truth file cannot hold it).
        self._walk_log: list[np.ndarray] = []
        # sensor -> tilt platform: the gimbal's mounting, then how the unit really sits in its slot
        self._Mt = (mounting_matrix(*mounting_deg) @ mounting_matrix(*truth.mounting_error_deg)).T
        self._Kinv = {k: np.linalg.inv(getattr(truth, k).K) for k in ("accel", "gyro", "mag")}
        self._lock = threading.Lock()
        I = math.radians(env.inclination_deg)
        self._g_world = (0.0, 0.0, env.gravity_mps2)  # specific force of a still sensor: up
        self._B_world = (env.field_magnitude * math.cos(I), 0.0, -env.field_magnitude * math.sin(I))
        #: ``cal-write-corrupt``: (value index, bit) of the float32 image every write stores flipped.
        self.corrupt_write = corrupt_write
        self._cal_range = FRAME_RANGE if output == "framed" else LINE_RANGE
        self._command = b""  # a partial command line
        self._replies = bytearray()  # reply lines not yet sent
        #: Output modes by the index of their first sample, in order: a register (calibrated) or None (raw).
        self._modes: list[tuple[int, Register | None]] = []
        #: The register as stored (after any corruption); None: empty.
        self.register: Register | None = None

    @property
    def first_seq(self) -> int:
        """The sequence number of the unit's first sample, made at ``start_s``: sample ``seq`` is made
        ``(seq - first_seq) / true_rate_hz`` seconds after the unit's start."""
        return self._seq0

    def _count_until(self, t_s: float) -> int:
        """Samples made from the start up to simulated time ``t_s``."""
        return max(math.floor((t_s - self.start_s) * self.true_rate_hz + 1e-9) + 1, 0)

    def next_seq_at(self, t_s: float) -> int:
        """The sequence number the unit will give its first sample after ``t_s``."""
        return self._seq0 + self._count_until(t_s)

    def _to_sensor(self, angles: FloatArray, v_world: tuple[float, float, float]) -> Vec:
        n = len(angles)
        v = (np.full(n, v_world[0]), np.full(n, v_world[1]), np.full(n, v_world[2]))
        return _times(self._Mt, _unrot_y(angles[:, 2], _unrot_x(angles[:, 1], _unrot_z(angles[:, 0], v))))

    def _samples(self) -> tuple[np.ndarray, np.ndarray]:
        present = self.physics.present_s()
        end = self._count_until(present)
        # samples whose interval is older than the kept history are lost, as from an overflowed buffer
        kept = self.physics.history_start_s()
        first = self._k
        if kept > -math.inf:
            first = max(first, math.ceil((kept - self.start_s) * self.true_rate_hz + 1e-9) + 1)
        if end <= first:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 9), dtype=np.int64)
        self._k = end
        k = np.arange(first, end, dtype=np.int64)
        n = len(k)
        t = self.start_s + k * self._period_s
        now = self.physics.angles_at(t)
        before = self.physics.angles_at(t - self._period_s)
        mid = 0.5 * (now + before)
        joint_dps = (now - before) / self._period_s  # mean joint rates over each sample interval
        # body rate on the tilt platform: Ry^T (Rx^T (pan_rate z) + roll_rate x) + tilt_rate y
        zero = np.zeros(n)
        w = _unrot_x(mid[:, 1], (zero, zero, joint_dps[:, 0]))
        w = _unrot_y(mid[:, 2], (w[0] + joint_dps[:, 1], w[1], w[2]))
        w = _times(self._Mt, (w[0], w[1] + joint_dps[:, 2], w[2]))
        tr = self.truth
        tau = t - self.start_s
        steps = self._walk_rng.standard_normal((n, 3)) * (tr.gyro_random_walk_dps * math.sqrt(self._period_s))
        walk = np.cumsum(np.vstack([self._walk, steps]), axis=0)[1:]  # sequential: chunks add up the same
        self._walk = walk[-1]
        self._walk_log.append(walk)
        drift = [tau * tr.gyro_drift_dps_per_s[i] + tr.gyro_warmup_dps[i] * (1.0 - np.exp(-tau / tr.gyro_warmup_tau_s))
                 + walk[:, i] for i in range(3)]
        out = np.empty((n, 9), dtype=np.int64)
        for col, kind, c, extra in (
            (0, "accel", self._to_sensor(now, self._g_world), (0.0, 0.0, 0.0)),
            (3, "gyro", w, drift),
            (6, "mag", self._to_sensor(now, self._B_world), (0.0, 0.0, 0.0)),
        ):
            sensor = getattr(tr, kind)
            noise = self._noise[kind].standard_normal((n, 3)) * sensor.noise_sd
            noisy = tuple(c[i] + sensor.bias[i] + extra[i] + noise[:, i] for i in range(3))
            raw = _times(self._Kinv[kind], noisy)  # u = K^-1 (c + b)
            for i in range(3):
                out[:, col + i] = np.clip(np.rint(raw[i]), *sensor.range)
        if self._modes:
            self._calibrate(k, out)
        return self._seq0 + k, out

    def random_walk_dps(self, first: int, end: int) -> FloatArray:
        """The gyro bias's random walk (deg/s, (n, 3)) at the unit's samples ``first`` to ``end - 1`` (counted
        from its first sample), as it was drawn: with ``UnitTruth.gyro_bias_dps`` the whole true bias."""
        with self._lock:
            made = np.vstack(self._walk_log) if self._walk_log else np.zeros((0, 3))
        if not 0 <= first <= end <= len(made):
            raise ValueError(f"samples {first}..{end} of the unit were not made (it made {len(made)})")
        return np.asarray(made[first:end], dtype=float)

    def _calibrate(self, k: np.ndarray, out: np.ndarray) -> None:
        """Samples in a calibrated mode through ``c = K u - b``, then to counts of the output scale (in place)."""
        mode = np.searchsorted([start for start, _ in self._modes], k, side="right") - 1  # -1: raw, before any
        for m, (_, reg) in enumerate(self._modes):
            rows = np.flatnonzero(mode == m)
            if reg is None or not len(rows):
                continue
            u = out[rows].astype(float)
            for col, kind in ((0, "accel"), (3, "gyro"), (6, "mag")):
                K, b, lsb = reg.gain(kind), reg.bias(kind), OUTPUT_LSB[kind]
                x, y, z = u[:, col], u[:, col + 1], u[:, col + 2]
                for i in range(3):  # element by element: the same digits for any chunk size
                    c = K[i][0] * x + K[i][1] * y + K[i][2] * z - b[i]
                    out[rows, col + i] = np.clip(np.rint(c / lsb), *self._cal_range)
        # a mode whose successor has begun is over
        while len(self._modes) > 1 and self._modes[1][0] <= self._k:
            self._modes.pop(0)
        if len(self._modes) == 1 and self._modes[0][1] is None and self._modes[0][0] <= self._k:
            self._modes.clear()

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

    def read_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """The samples made since the last read: sequence numbers and the nine raw counts."""
        with self._lock:
            return self._samples()

    def read_available(self) -> bytes:
        with self._lock:
            replies = bytes(self._replies)
            self._replies.clear()
            seq, data = self._samples()
            return replies + (self._encode(seq, data) if len(seq) else b"")

    def write(self, data: bytes) -> None:
        """Commands to the unit's calibration register (``$CAL,...`` lines); other bytes are ignored."""
        with self._lock:
            self._command += data
            *lines, self._command = self._command.split(b"\n")
            if len(self._command) > _MAX_COMMAND_BYTES:
                self._command = b""
                self._replies += encode_err("framing")
            for line in lines:
                start = line.find(b"$")
                if start >= 0:
                    self._replies += self._apply(line[start:])

    def _apply(self, line: bytes) -> bytes:
        try:
            command = parse_command(line)
        except CalProtocolError as exc:
            return encode_err(exc.reason)
        # the new mode starts with the first sample made after the present
        first = self._count_until(self.physics.present_s())
        if isinstance(command, WriteCommand):
            reg = command.register
            if self.corrupt_write is not None:
                reg = reg.with_bit_flipped(*self.corrupt_write)
            self.register = reg
            self._modes.append((first, reg))
        else:
            self._modes.append((first, None))
        return encode_ok(self._seq0 + first)
