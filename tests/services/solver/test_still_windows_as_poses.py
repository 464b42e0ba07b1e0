"""A rotation step with ``still_as_static``: its still windows become static poses of the accelerometer
and magnetometer datasets, at the poses the station reported for them."""

from __future__ import annotations

import numpy as np
import pytest

from services.solver.assembler import RunAssembler, RunReady
from services.solver.run_datasets import static_pose_count
from shared.wire.messages import Pose, RunCompleted, RunStarted, Segment, SegmentKind, SlotInfo, SlotRange
from shared.wire.samples import SampleBlockHeader

RATE = 256.0
STATIC = Pose(roll_deg=180.0)
BEFORE, AFTER = Pose(roll_deg=-90.0), Pose(roll_deg=90.0)
#: (kind, step, pose, first_seq, end_seq); the accelerometer reads the segment's index times 100 counts.
SPANS = [(SegmentKind.STATIC, 0, STATIC, 0, 256), (SegmentKind.STILL_BEFORE, 1, BEFORE, 300, 556),
         (SegmentKind.ROTATION, 1, AFTER, 556, 1068), (SegmentKind.STILL_AFTER, 1, AFTER, 1068, 1324)]


def _dataset(still_as_static: bool | None) -> tuple[RunReady, np.ndarray]:
    rotation: dict[str, object] = {"kind": "rotation", "axis": "x", "gimbal_axis": "roll", "start_deg": -90,
                                   "end_deg": 90}
    if still_as_static is not None:
        rotation["still_as_static"] = still_as_static
    started = RunStarted(station="st1", line="l", run_id="r1", started_at="t", routine_name="r", routine_hash="h",
                         routine={"steps": [{"kind": "poses", "poses_deg": [[0, 180, 0]]}, rotation]},
                         software_version="0", slots=[SlotInfo(slot=0, unit_serial="U1", rate_hz=RATE)],
                         segments_expected=len(SPANS), mounting_deg=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(5)
    seq = np.arange(0, 1324, dtype=np.int64)
    data = rng.integers(-3, 4, size=(len(seq), 9)).astype(np.int64)
    asm = RunAssembler()
    out = asm.on_event("st1", started)
    for i, (kind, step, pose, first, end) in enumerate(SPANS):
        data[first:end, 0:3] += 100 * (i + 1)
        data[first:end, 6:9] -= 10 * (i + 1)
        rotation_kind = kind is not SegmentKind.STATIC
        out += asm.on_event("st1", Segment(
            run_id="r1", index=i, step=step, kind=kind, pose=pose, rotation_axis="x" if rotation_kind else None,
            rotation_angle_deg=180.0 if rotation_kind else None, ranges=[SlotRange(slot=0, first_seq=first,
                                                                                   end_seq=end)],
            t_first_s=first / RATE, t_end_s=end / RATE, expected_s=(end - first) / RATE))
    header = SampleBlockHeader(station="st1", run_id="r1", slot=0, unit_serial="U1", block=0, count=len(seq),
                               rate_hz=RATE, t0_s=0.0)
    out += asm.on_block("st1", header, seq, data)
    out += asm.on_event("st1", RunCompleted(run_id="r1", ended_at="t", segments=len(SPANS), blocks={0: 1}))
    ready = [o for o in out if isinstance(o, RunReady)]
    assert len(ready) == 1
    return ready[0], data


def test_the_still_windows_are_static_poses_of_the_accel_and_mag_datasets() -> None:
    ready, data = _dataset(True)
    d = ready.datasets[0]
    np.testing.assert_array_equal(d.poses_deg, [[0, 180, 0], [0, -90, 0], [0, 90, 0]])
    for row, (_, _, _, first, end) in zip(range(3), [SPANS[0], SPANS[1], SPANS[3]], strict=True):
        np.testing.assert_allclose(d.accel[row], data[first:end, 0:3].mean(axis=0))
        np.testing.assert_allclose(d.mag[row], data[first:end, 6:9].mean(axis=0))
    # the windows are still the gyro's stationary means, and their stillness is taken once
    g = d.gyro[0]
    np.testing.assert_allclose(g.raw[0], data[300:556, 3:6].mean(axis=0))
    assert g.still_counts == (256, 256)
    assert sorted(s.segment for s in d.stillness) == [0, 1, 3]


@pytest.mark.parametrize("flag", [False, None])
def test_without_the_flag_the_still_windows_are_only_the_gyros(flag: bool | None) -> None:
    d = _dataset(flag)[0].datasets[0]
    np.testing.assert_array_equal(d.poses_deg, [[0, 180, 0]])
    assert len(d.accel) == len(d.mag) == 1 and sorted(s.segment for s in d.stillness) == [0, 1, 3]


@pytest.mark.parametrize("flag", [True, False, None])
def test_the_run_start_says_how_many_static_poses_its_datasets_will_have(flag: bool | None) -> None:
    """The solver builds its solvers for a new shape from the run's start (``static_pose_count``)."""
    ready, _ = _dataset(flag)
    assert static_pose_count(ready.started) == len(ready.datasets[0].accel) == (3 if flag else 1)
