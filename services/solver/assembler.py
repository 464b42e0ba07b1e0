"""Runs from the bus to the report's datasets: follows each run's events and sample blocks.

Static poses are the ``static`` segments, and the still windows before and after a rotation whose step
says ``still_as_static`` (their samples are as still, their pose is the step's): those windows serve
both the gyro's stationary means (eq. 8) and the accelerometer and magnetometer fits (eq. 6).

A run becomes datasets only when it is complete: its ``RunCompleted`` arrived, every segment the
routine announced was received and every sample block of every slot is there (block numbers 0..n-1,
in any order, duplicates ignored). Lost blocks are waited for a grace period, then the run is failed
with the missing block numbers; an incomplete run is never fitted.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from services.calibration.crosscheck import sample_period
from shared.sensor_model import SensorKind
from shared.unit_dataset import GyroDataset, SegmentTime, Stillness, Timing, UnitDataset
from shared.wire.messages import RunAborted, RunCompleted, RunStarted, RunVerified, Segment, SegmentKind
from shared.wire.samples import SampleBlockHeader

_AXIS = {"x": 0, "y": 1, "z": 2}
_COLS = {SensorKind.ACCEL: slice(0, 3), SensorKind.GYRO: slice(3, 6), SensorKind.MAG: slice(6, 9)}


@dataclass(frozen=True)
class RunReady:
    started: RunStarted
    completed: RunCompleted
    datasets: list[UnitDataset]
    #: Monotonic time of the run's last event, for latency figures.
    ready_at: float


@dataclass(frozen=True)
class RunFailed:
    station: str
    run_id: str
    serials: list[str]
    reason: str
    #: The station itself aborted the run (``run_aborted``), as against data lost or a station gone.
    aborted: bool = False


Outcome = RunReady | RunFailed


@dataclass
class _Run:
    station: str
    started: RunStarted | None = None
    segments: dict[int, Segment] = field(default_factory=dict)
    blocks: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    completed: RunCompleted | None = None
    completed_at: float = 0.0
    lost_at: float | None = None
    last_seen: float = field(default_factory=time.monotonic)


#: Run ids remembered after a run ended, so late messages of it are recognised (bounded: oldest forgotten).
_FINISHED_KEPT = 10_000


class RunAssembler:
    def __init__(self, grace_s: float = 5.0, idle_timeout_s: float = 600.0) -> None:
        self.grace_s = grace_s
        #: A run that receives nothing for this long is failed: its station is alive but silent (hung).
        self.idle_timeout_s = idle_timeout_s
        # Runs are keyed by station and run id: one station's messages never touch another's run.
        self._runs: dict[tuple[str, str], _Run] = {}
        self._finished: OrderedDict[tuple[str, str], None] = OrderedDict()
        self.counters = {"blocks": 0, "duplicate_blocks": 0, "late_blocks": 0, "runs_ready": 0, "runs_failed": 0}

    def in_progress(self) -> list[str]:
        return sorted(rid for _, rid in self._runs)

    def has(self, station: str, run_id: str) -> bool:
        """The run is being assembled here."""
        return (station, run_id) in self._runs

    def finished(self, station: str, run_id: str) -> bool:
        """The run ended here (ready or failed) and is remembered."""
        return (station, run_id) in self._finished

    def knows(self, station: str, run_id: str) -> bool:
        return self.has(station, run_id) or self.finished(station, run_id)

    def _run(self, station: str, run_id: str) -> _Run | None:
        if (station, run_id) in self._finished:
            return None
        run = self._runs.setdefault((station, run_id), _Run(station))
        run.last_seen = time.monotonic()
        return run

    def _finish(self, key: tuple[str, str]) -> None:
        self._finished[key] = None
        while len(self._finished) > _FINISHED_KEPT:
            self._finished.popitem(last=False)

    def on_block(self, station: str, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> list[Outcome]:
        run = self._run(station, header.run_id)
        if run is None:
            self.counters["late_blocks"] += 1
            return []
        self.counters["blocks"] += 1
        per_slot = run.blocks.setdefault(header.slot, {})
        if header.block in per_slot:
            self.counters["duplicate_blocks"] += 1
            return []
        per_slot[header.block] = (seq, data)
        return self._try_finish((station, header.run_id))

    def on_event(self, station: str, event: RunStarted | Segment | RunCompleted | RunAborted | RunVerified
                 ) -> list[Outcome]:
        if isinstance(event, RunVerified):  # after the fit, not part of the run's data: the solver takes it
            return []
        run = self._run(station, event.run_id)
        if run is None:
            return []
        if isinstance(event, RunStarted):
            if event.station != station:
                return [self._fail((station, event.run_id), f"run {event.run_id} was announced for station "
                                                             f"{event.station!r} under station {station!r}'s key")]
            run.started = event
        elif isinstance(event, Segment):
            run.segments[event.index] = event
        elif isinstance(event, RunCompleted):
            run.completed = event
            run.completed_at = time.monotonic()
        else:
            return [self._fail((station, event.run_id), f"the station aborted the run: {event.reason}", aborted=True)]
        return self._try_finish((station, event.run_id))

    def station_lost(self, station: str) -> bool:
        """The station's liveliness token went away. Its unfinished runs are failed by ``poll`` unless their
        last messages, which may still be on their way, arrive within the grace period. True if it had any."""
        now = time.monotonic()
        lost = False
        for run in self._runs.values():
            if run.station == station and run.completed is None:
                run.lost_at = now
                lost = True
        return lost

    def poll(self) -> list[Outcome]:
        """Fail runs whose missing blocks, or whose end after their station left, did not come in time."""
        now = time.monotonic()
        out: list[Outcome] = []
        for key, run in list(self._runs.items()):
            rid = key[1]
            if run.completed is not None and now - run.completed_at > self.grace_s:
                out.append(self._fail(key, self._missing(run) or "the run's events are incomplete"))
            elif run.completed is None and run.lost_at is not None and now - run.lost_at > self.grace_s:
                out.append(self._fail(key, f"station {run.station} left the bus before the run completed "
                                           "(crashed or disconnected); nothing is fitted for it. Run the units again."))
            elif now - run.last_seen > self.idle_timeout_s:
                out.append(self._fail(key, f"nothing was received for run {rid} of station {run.station} for "
                                           f"{self.idle_timeout_s:g} s while the station stayed on the bus (hung or "
                                           "its messages are lost); nothing is fitted for it. Run the units again."))
        return out

    def _fail(self, key: tuple[str, str], reason: str, aborted: bool = False) -> RunFailed:
        run = self._runs.pop(key)
        self._finish(key)
        run_id = key[1]
        self.counters["runs_failed"] += 1
        serials = [s.unit_serial for s in run.started.slots] if run.started else []
        return RunFailed(run.station, run_id, serials, reason, aborted)

    def _missing(self, run: _Run) -> str:
        if run.started is None or run.completed is None:
            return "the run's start or end event was not received"
        problems = []
        expected = run.started.segments_expected
        if run.completed.segments != expected:
            problems.append(f"the station measured {run.completed.segments} of {expected} segments")
        got = sorted(run.segments)
        if got != list(range(run.completed.segments)):
            lost = sorted(set(range(run.completed.segments)) - set(got))
            problems.append(f"segment event(s) {lost[:10]} were not received")
        for slot, n in run.completed.blocks.items():
            have = run.blocks.get(int(slot), {})
            lost = sorted(set(range(n)) - set(have))
            if lost:
                problems.append(f"slot {slot}: {len(lost)} of {n} sample blocks lost ({lost[:10]})")
        return "; ".join(problems)

    def _try_finish(self, key: tuple[str, str]) -> list[Outcome]:
        run = self._runs[key]
        if run.started is None or run.completed is None:
            return []
        missing = self._missing(run)
        if missing:
            # segments the station never measured will not come: fail now; lost blocks may still arrive
            if run.completed.segments != run.started.segments_expected:
                return [self._fail(key, missing)]
            return []
        datasets = [self._dataset(run, slot.slot) for slot in run.started.slots]
        del self._runs[key]
        self._finish(key)
        self.counters["runs_ready"] += 1
        return [RunReady(run.started, run.completed, datasets, time.monotonic())]

    def _dataset(self, run: _Run, slot: int) -> UnitDataset:
        assert run.started is not None
        info = next(s for s in run.started.slots if s.slot == slot)  # slot comes from run.started.slots
        blocks = run.blocks.get(slot, {})
        if blocks:
            seq = np.concatenate([blocks[i][0] for i in sorted(blocks)])
            data = np.concatenate([blocks[i][1] for i in sorted(blocks)])
            order = np.argsort(seq, kind="stable")
            seq, data = seq[order], data[order]
        else:
            seq, data = np.zeros(0, dtype=np.int64), np.zeros((0, 9), dtype=np.int64)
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

        segs = [run.segments[i] for i in sorted(run.segments)]
        timing = _timing(segs, slot, 1.0 / info.rate_hz)
        period_s = timing.period_s
        still: list[Stillness] = []  # every static pose and still window

        def stillness(seg: Segment, x: np.ndarray) -> None:
            r = next((r for r in seg.ranges if r.slot == slot), None)
            if r is not None and len(x) >= 2:
                still.append(Stillness(segment=seg.index, kind=seg.kind.value, mid_seq=(r.first_seq + r.end_seq) / 2,
                                       gyro_mean=x[:, 3:6].mean(axis=0), gyro_sd=x[:, 3:6].std(axis=0, ddof=1),
                                       accel_sd=x[:, 0:3].std(axis=0, ddof=1), samples=len(x)))

        as_static = _still_as_static_steps(run.started)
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
            mounting_deg=run.started.mounting_deg, stillness=tuple(still), timing=timing, counter=info.counter,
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
