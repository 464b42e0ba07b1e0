"""A complete run made into the report's datasets, one per unit: static means per pose, each rotation with
its stationary means as first and last rows, and the evidence the independent checks need (the segments'
clock marks and durations, every still window's spread).

Static poses are the ``static`` segments, and the still windows before and after a rotation whose step
says ``still_as_static`` (their samples are as still, their pose is the step's): those windows serve
both the gyro's stationary means (eq. 8) and the accelerometer and magnetometer fits (eq. 6).
"""

from __future__ import annotations

import numpy as np

from services.calibration.crosscheck import sample_period
from shared.sensor_model import SensorKind
from shared.unit_dataset import GyroDataset, SegmentTime, Stillness, Timing, UnitDataset
from shared.wire.messages import RunStarted, Segment, SegmentKind

_AXIS = {"x": 0, "y": 1, "z": 2}
_COLS = {SensorKind.ACCEL: slice(0, 3), SensorKind.GYRO: slice(3, 6), SensorKind.MAG: slice(6, 9)}

#: One sample block as received: the device's sample numbers and the raw counts (samples x 9).
Block = tuple[np.ndarray, np.ndarray]


class _Windows:
    """Every segment's samples of one slot as index ranges into the run's samples, and their statistics
    taken at once (a run has dozens of segments: one reduction each, not one per segment and sensor)."""

    def __init__(self, data: np.ndarray, bounds: dict[int, tuple[int, int]],
                 rails: dict[SensorKind, tuple[int, int] | None]) -> None:
        self.bounds = bounds
        keys = [k for k, (lo, hi) in bounds.items() if hi > lo]
        self._row = {k: i for i, k in enumerate(keys)}
        lo = np.array([bounds[k][0] for k in keys], dtype=np.int64)
        n = np.array([bounds[k][1] - bounds[k][0] for k in keys], dtype=np.int64)
        self.n = n
        if not keys:
            self.mean = self.sd = np.zeros((0, 9))
            self.hit = {kind: np.zeros((0, 3), dtype=bool) for kind in rails}
            return
        # the rows of every segment, one after another (segments may overlap or leave gaps)
        starts = np.r_[0, np.cumsum(n)[:-1]]
        rows = np.repeat(lo - starts, n) + np.arange(int(n.sum()))
        picked = data[rows]
        x = picked.astype(float)
        self.mean = np.add.reduceat(x, starts, axis=0) / n[:, None]
        dev = x - np.repeat(self.mean, n, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.sd = np.sqrt(np.add.reduceat(dev * dev, starts, axis=0) / (n - 1)[:, None])
        self.sd[n < 2] = np.nan
        self.hit = {}
        for kind, r in rails.items():
            cols = picked[:, _COLS[kind]]
            at = (cols <= r[0]) | (cols >= r[1]) if r is not None else np.zeros(cols.shape, dtype=bool)
            self.hit[kind] = np.logical_or.reduceat(at, starts, axis=0)

    def count(self, index: int) -> int:
        lo, hi = self.bounds.get(index, (0, 0))
        return max(hi - lo, 0)

    def mean_of(self, index: int) -> np.ndarray:
        return np.asarray(self.mean[self._row[index]])

    def sd_of(self, index: int) -> np.ndarray:
        return np.asarray(self.sd[self._row[index]])

    def rails_hit(self, index: int, kind: SensorKind) -> np.ndarray:
        return np.asarray(self.hit[kind][self._row[index]])


def unit_dataset(started: RunStarted, segments: dict[int, Segment], slot_blocks: dict[int, Block],
                 slot: int) -> UnitDataset:
    """The dataset of the unit in ``slot`` from a complete run: its start, its segments by index and the slot's
    sample blocks by block number."""
    info = next(s for s in started.slots if s.slot == slot)  # slot comes from started.slots
    blocks = slot_blocks
    if blocks:
        seq = np.concatenate([blocks[i][0] for i in sorted(blocks)])
        data = np.concatenate([blocks[i][1] for i in sorted(blocks)])
        order = np.argsort(seq, kind="stable")
        seq, data = seq[order], data[order]
    else:
        seq, data = np.zeros(0, dtype=np.int64), np.zeros((0, 9), dtype=np.int32)
    ranges = {SensorKind.ACCEL: info.accel_range, SensorKind.GYRO: info.gyro_range,
              SensorKind.MAG: info.mag_range}
    problems: dict[SensorKind, str] = {}
    segs = [segments[i] for i in sorted(segments)]
    mine = {seg.index: r for seg in segs if (r := next((r for r in seg.ranges if r.slot == slot), None)) is not None}
    bounds: dict[int, tuple[int, int]] = {}
    if mine:
        edges = np.searchsorted(seq, [v for r in mine.values() for v in (r.first_seq, r.end_seq)])
        bounds = {index: (int(edges[2 * i]), int(edges[2 * i + 1])) for i, index in enumerate(mine)}
    win = _Windows(data, bounds, ranges)

    def samples(seg: Segment) -> np.ndarray:
        if seg.index not in bounds:
            problems.setdefault(SensorKind.ACCEL, f"segment {seg.index} names no sample range for slot {slot}")
            problems.setdefault(SensorKind.MAG, problems[SensorKind.ACCEL])
            problems.setdefault(SensorKind.GYRO, problems[SensorKind.ACCEL])
            return data[:0]
        lo, hi = bounds[seg.index]
        return data[lo:hi]

    def saturated(kind: SensorKind, seg: Segment, where: str) -> None:
        rails = ranges[kind]
        if rails is not None and kind not in problems and win.count(seg.index) > 0:
            hit = win.rails_hit(seg.index, kind)
            if hit.any():
                axes = ", ".join("xyz"[i] for i in np.flatnonzero(hit))
                problems[kind] = (f"{kind.value} axis {axes} saturated at the ADC rails {list(rails)} {where}; "
                                  "a clipped sample carries no gain information. Lower the range setting "
                                  "or the rotation speed.")

    timing = _timing(segs, slot, 1.0 / info.rate_hz)
    period_s = timing.period_s
    still: list[Stillness] = []  # every static pose and still window

    def stillness(seg: Segment) -> None:
        r = mine.get(seg.index)
        n = win.count(seg.index)
        if r is not None and n >= 2:
            mean, sd = win.mean_of(seg.index), win.sd_of(seg.index)
            still.append(Stillness(segment=seg.index, kind=seg.kind.value, mid_seq=(r.first_seq + r.end_seq) / 2,
                                   gyro_mean=mean[3:6], gyro_sd=sd[3:6], accel_sd=sd[0:3], samples=n))

    as_static = _still_as_static_steps(started)
    poses, accel, mag, accel_sd, mag_sd, counts = [], [], [], [], [], []
    for seg in segs:
        window = seg.kind in (SegmentKind.STILL_BEFORE, SegmentKind.STILL_AFTER) and seg.step in as_static
        if seg.kind is not SegmentKind.STATIC and not window:
            continue
        n = len(samples(seg))
        if n == 0:
            problems.setdefault(SensorKind.ACCEL, f"no samples at pose {seg.index}")
            problems.setdefault(SensorKind.MAG, f"no samples at pose {seg.index}")
            continue
        saturated(SensorKind.ACCEL, seg, f"at pose {seg.index}")
        saturated(SensorKind.MAG, seg, f"at pose {seg.index}")
        if not window:  # a still window's stillness is taken with its rotation below
            stillness(seg)
        mean, spread = win.mean_of(seg.index), win.sd_of(seg.index)
        poses.append([seg.pose.pan_deg, seg.pose.roll_deg, seg.pose.tilt_deg])
        accel.append(mean[0:3])
        mag.append(mean[6:9])
        accel_sd.append(spread[0:3])
        mag_sd.append(spread[6:9])
        counts.append(n)
    gyro: dict[int, GyroDataset] = {}
    by_step: dict[int, dict[SegmentKind, Segment]] = {}
    for seg in segs:
        if seg.kind is not SegmentKind.STATIC:
            by_step.setdefault(seg.step, {})[seg.kind] = seg
    g = slice(3, 6)
    f = np.r_[0:3, 6:9]  # accelerometer and magnetometer columns
    for parts in by_step.values():
        before, rot, after = (parts.get(k) for k in
                              (SegmentKind.STILL_BEFORE, SegmentKind.ROTATION, SegmentKind.STILL_AFTER))
        if before is None or rot is None or after is None or rot.rotation_axis is None:
            problems[SensorKind.GYRO] = "a gyro rotation lacks its stationary segment before or after"
            continue
        axis = _AXIS[rot.rotation_axis]
        nb, xr, na = len(samples(before)), samples(rot), len(samples(after))
        r = mine.get(rot.index)
        if r is None:
            continue
        if len(xr) != r.end_seq - r.first_seq:
            problems[SensorKind.GYRO] = (f"rotation {rot.rotation_axis}: {r.end_seq - r.first_seq - len(xr)} "
                                         "samples missing (device gaps); the integral of eq. 7 needs them all")
        if nb < 2 or na < 2:
            problems[SensorKind.GYRO] = f"rotation {rot.rotation_axis}: no stationary samples before or after"
            continue
        saturated(SensorKind.GYRO, rot, f"during rotation {rot.rotation_axis}")
        stillness(before)
        stillness(after)
        mb, ma = win.mean_of(before.index), win.mean_of(after.index)
        sb, sa = win.sd_of(before.index), win.sd_of(after.index)
        # both windows' deviations from their own means, as one spread
        noise_sd = np.sqrt(((nb - 1) * sb[g] ** 2 + (na - 1) * sa[g] ** 2) / (nb + na - 1))
        gyro[axis] = GyroDataset(
            axis=axis, raw=np.vstack([mb[g], xr[:, g], ma[g]]).astype(float),
            angle_deg=float(rot.rotation_angle_deg or 0.0), period_s=period_s, noise_sd=noise_sd,
            field_raw=np.vstack([mb[f], xr[:, f], ma[f]]).astype(float),
            still_counts=(nb, na), period_sd_s=timing.measured_sd_s or 0.0,
            field_still_sd=np.vstack([sb[f], sa[f]]),
        )
    return UnitDataset(
        unit_serial=info.unit_serial, slot=slot, poses_deg=np.asarray(poses, dtype=float).reshape(-1, 3),
        accel=np.asarray(accel, dtype=float).reshape(-1, 3), mag=np.asarray(mag, dtype=float).reshape(-1, 3),
        gyro=gyro, rate_hz=info.rate_hz, ranges=ranges, problems=problems,
        mounting_deg=started.mounting_deg, stillness=tuple(still), timing=timing, counter=info.counter,
        accel_pose_sd=np.asarray(accel_sd, dtype=float).reshape(-1, 3),
        mag_pose_sd=np.asarray(mag_sd, dtype=float).reshape(-1, 3),
        pose_counts=np.asarray(counts, dtype=float),
    )


def static_pose_count(started: RunStarted) -> int:
    """The static poses the run's accelerometer and magnetometer datasets will have, from its start alone:
    every segment but the rotations' three, and the still windows of ``still_as_static`` steps."""
    steps = started.routine.get("steps", [])
    rotations = sum(1 for step in (steps if isinstance(steps, list) else [])
                    if isinstance(step, dict) and step.get("kind") == "rotation")
    return max(started.segments_expected - 3 * rotations, 0) + 2 * len(_still_as_static_steps(started))


def _still_as_static_steps(started: RunStarted) -> set[int]:
    """The routine's rotation steps whose still windows are static poses too (``still_as_static``): the
    station's routine as announced at the start of the run."""
    steps = started.routine.get("steps", [])
    return {i for i, step in enumerate(steps if isinstance(steps, list) else [])
            if isinstance(step, dict) and step.get("kind") == "rotation" and step.get("still_as_static") is True}


def _timing(segs: list[Segment], slot: int, nominal_period_s: float) -> Timing:
    """The slot's sample period from the segments' clock marks, and every segment's duration."""
    seq: list[float] = []
    t: list[float] = []
    times = []
    for seg in segs:
        r = next((r for r in seg.ranges if r.slot == slot), None)
        if r is None:
            continue
        times.append(SegmentTime(segment=seg.index, kind=seg.kind.value, samples=r.end_seq - r.first_seq,
                                 expected_s=seg.expected_s))
        if seg.t_first_s is not None and seg.t_end_s is not None:
            seq += [r.first_seq, r.end_seq]
            t += [seg.t_first_s, seg.t_end_s]
    est = sample_period(np.asarray(seq), np.asarray(t)) if seq else None
    if est is None:
        return Timing(nominal_period_s=nominal_period_s, segments=tuple(times))
    return Timing(nominal_period_s=nominal_period_s, measured_period_s=est.period_s, measured_sd_s=est.sd_s,
                  marks=est.marks, segments=tuple(times))
