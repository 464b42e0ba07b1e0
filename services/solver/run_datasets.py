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

    def samples(seg: Segment) -> np.ndarray:
        r = next((r for r in seg.ranges if r.slot == slot), None)
        if r is None:
            problems.setdefault(SensorKind.ACCEL, f"segment {seg.index} names no sample range for slot {slot}")
            problems.setdefault(SensorKind.MAG, problems[SensorKind.ACCEL])
            problems.setdefault(SensorKind.GYRO, problems[SensorKind.ACCEL])
            return data[:0]
        lo, hi = np.searchsorted(seq, [r.first_seq, r.end_seq])
        return data[lo:hi]

    def saturated(kind: SensorKind, x: np.ndarray, where: str) -> None:
        rails = ranges[kind]
        if rails is not None and kind not in problems:
            cols = x[:, _COLS[kind]]
            hit = np.any((cols <= rails[0]) | (cols >= rails[1]), axis=0)
            if hit.any():
                axes = ", ".join("xyz"[i] for i in np.flatnonzero(hit))
                problems[kind] = (f"{kind.value} axis {axes} saturated at the ADC rails {list(rails)} {where}; "
                                  "a clipped sample carries no gain information. Lower the range setting "
                                  "or the rotation speed.")

    segs = [segments[i] for i in sorted(segments)]
    timing = _timing(segs, slot, 1.0 / info.rate_hz)
    period_s = timing.period_s
    still: list[Stillness] = []  # every static pose and still window

    def stillness(seg: Segment, x: np.ndarray) -> None:
        r = next((r for r in seg.ranges if r.slot == slot), None)
        if r is not None and len(x) >= 2:
            still.append(Stillness(segment=seg.index, kind=seg.kind.value, mid_seq=(r.first_seq + r.end_seq) / 2,
                                   gyro_mean=x[:, 3:6].mean(axis=0), gyro_sd=x[:, 3:6].std(axis=0, ddof=1),
                                   accel_sd=x[:, 0:3].std(axis=0, ddof=1), samples=len(x)))

    as_static = _still_as_static_steps(started)
    poses, accel, mag, accel_sd, mag_sd, counts = [], [], [], [], [], []
    for seg in segs:
        window = seg.kind in (SegmentKind.STILL_BEFORE, SegmentKind.STILL_AFTER) and seg.step in as_static
        if seg.kind is not SegmentKind.STATIC and not window:
            continue
        x = samples(seg)
        if len(x) == 0:
            problems.setdefault(SensorKind.ACCEL, f"no samples at pose {seg.index}")
            problems.setdefault(SensorKind.MAG, f"no samples at pose {seg.index}")
            continue
        saturated(SensorKind.ACCEL, x, f"at pose {seg.index}")
        saturated(SensorKind.MAG, x, f"at pose {seg.index}")
        if not window:  # a still window's stillness is taken with its rotation below
            stillness(seg, x)
        poses.append([seg.pose.pan_deg, seg.pose.roll_deg, seg.pose.tilt_deg])
        accel.append(x[:, 0:3].mean(axis=0))
        mag.append(x[:, 6:9].mean(axis=0))
        spread = x[:, 0:9].std(axis=0, ddof=1) if len(x) >= 2 else np.full(9, np.nan)
        accel_sd.append(spread[0:3])
        mag_sd.append(spread[6:9])
        counts.append(len(x))
    gyro: dict[int, GyroDataset] = {}
    by_step: dict[int, dict[SegmentKind, Segment]] = {}
    for seg in segs:
        if seg.kind is not SegmentKind.STATIC:
            by_step.setdefault(seg.step, {})[seg.kind] = seg
    for parts in by_step.values():
        before, rot, after = (parts.get(k) for k in
                              (SegmentKind.STILL_BEFORE, SegmentKind.ROTATION, SegmentKind.STILL_AFTER))
        if before is None or rot is None or after is None or rot.rotation_axis is None:
            problems[SensorKind.GYRO] = "a gyro rotation lacks its stationary segment before or after"
            continue
        axis = _AXIS[rot.rotation_axis]
        xb, xr, xa = samples(before), samples(rot), samples(after)
        r = next((r for r in rot.ranges if r.slot == slot), None)
        if r is None:
            continue
        if len(xr) != r.end_seq - r.first_seq:
            problems[SensorKind.GYRO] = (f"rotation {rot.rotation_axis}: {r.end_seq - r.first_seq - len(xr)} "
                                         "samples missing (device gaps); the integral of eq. 7 needs them all")
        if len(xb) < 2 or len(xa) < 2:
            problems[SensorKind.GYRO] = f"rotation {rot.rotation_axis}: no stationary samples before or after"
            continue
        saturated(SensorKind.GYRO, xr, f"during rotation {rot.rotation_axis}")
        stillness(before, xb)
        stillness(after, xa)
        g = slice(3, 6)
        f = np.r_[0:3, 6:9]  # accelerometer and magnetometer columns
        still_dev = np.vstack([xb[:, g] - xb[:, g].mean(axis=0), xa[:, g] - xa[:, g].mean(axis=0)])
        gyro[axis] = GyroDataset(
            axis=axis, raw=np.vstack([xb[:, g].mean(axis=0), xr[:, g], xa[:, g].mean(axis=0)]).astype(float),
            angle_deg=float(rot.rotation_angle_deg or 0.0), period_s=period_s,
            noise_sd=still_dev.std(axis=0, ddof=1),
            field_raw=np.vstack([xb[:, f].mean(axis=0), xr[:, f], xa[:, f].mean(axis=0)]).astype(float),
            still_counts=(len(xb), len(xa)), period_sd_s=timing.measured_sd_s or 0.0,
            field_still_sd=np.vstack([xb[:, f].std(axis=0, ddof=1), xa[:, f].std(axis=0, ddof=1)]),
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
