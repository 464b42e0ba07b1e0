"""A complete run made into its unit's dataset: every segment's statistics as numpy takes them segment by
segment, and samples at the ADC rails named by sensor, axis and segment."""

from __future__ import annotations

import numpy as np

from services.solver.run_datasets import unit_dataset
from shared.sensor_model import SensorKind
from shared.wire.messages import RunStarted, Segment, SlotInfo, SlotRange
from tests.services.solver.test_still_windows_as_poses import RATE, SPANS

RAILS = (-9000, 9000)


def _run(data: np.ndarray, spans: list[tuple[object, int, object, int, int]] = SPANS) -> tuple[RunStarted,
                                                                                              dict[int, Segment]]:
    rotation = {"kind": "rotation", "axis": "x", "gimbal_axis": "roll", "start_deg": -90, "end_deg": 90,
                "still_as_static": True}
    started = RunStarted(station="st1", line="l", run_id="r1", started_at="t", routine_name="r", routine_hash="h",
                         routine={"steps": [{"kind": "poses", "poses_deg": [[0, 180, 0]]}, rotation]},
                         software_version="0", segments_expected=len(spans), mounting_deg=(0.0, 0.0, 0.0),
                         slots=[SlotInfo(slot=0, unit_serial="U1", rate_hz=RATE, accel_range=RAILS,
                                         gyro_range=RAILS, mag_range=RAILS)])
    segments = {}
    for i, (kind, step, pose, first, end) in enumerate(spans):
        rotation_kind = i > 0
        segments[i] = Segment(run_id="r1", index=i, step=step, kind=kind, pose=pose,  # type: ignore[arg-type]
                              rotation_axis="x" if rotation_kind else None,
                              rotation_angle_deg=180.0 if rotation_kind else None,
                              ranges=[SlotRange(slot=0, first_seq=first, end_seq=end)],
                              t_first_s=first / RATE, t_end_s=end / RATE, expected_s=(end - first) / RATE)
    return started, segments


def _data(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    seq = np.arange(0, 1324, dtype=np.int64)
    data = (rng.normal(scale=3.0, size=(len(seq), 9)) + rng.uniform(-8000, 8000, size=9)).astype(np.int32)
    return seq, data


def test_the_statistics_are_each_segments_own() -> None:
    seq, data = _data()
    started, segments = _run(data)
    # the blocks out of order and split: the dataset sorts them by sample number
    d = unit_dataset(started, segments, {1: (seq[700:], data[700:]), 0: (seq[:700], data[:700])}, 0)
    x = data.astype(float)
    for row, (first, end) in enumerate([(0, 256), (300, 556), (1068, 1324)]):
        np.testing.assert_allclose(d.accel[row], x[first:end, 0:3].mean(axis=0), rtol=1e-13)
        np.testing.assert_allclose(d.mag_pose_sd[row], x[first:end, 6:9].std(axis=0, ddof=1), rtol=1e-10)
        assert d.pose_counts[row] == end - first
    g = d.gyro[0]
    before, after = x[300:556], x[1068:1324]
    np.testing.assert_allclose(g.field_still_sd, np.vstack([before[:, [0, 1, 2, 6, 7, 8]].std(axis=0, ddof=1),
                                                            after[:, [0, 1, 2, 6, 7, 8]].std(axis=0, ddof=1)]),
                               rtol=1e-10)
    dev = np.vstack([before[:, 3:6] - before[:, 3:6].mean(axis=0), after[:, 3:6] - after[:, 3:6].mean(axis=0)])
    np.testing.assert_allclose(g.noise_sd, dev.std(axis=0, ddof=1), rtol=1e-10)
    np.testing.assert_array_equal(g.raw[1:-1], x[556:1068, 3:6])
    still = {s.segment: s for s in d.stillness}
    np.testing.assert_allclose(still[3].gyro_sd, after[:, 3:6].std(axis=0, ddof=1), rtol=1e-10)
    assert still[1].samples == 256 and d.problems == {}


def test_a_sample_at_a_rail_names_its_sensor_axis_and_segment() -> None:
    seq, data = _data()
    data[100, 7] = RAILS[1]  # magnetometer y at the static pose
    data[800, 5] = RAILS[0]  # gyro z during the rotation
    started, segments = _run(data)
    d = unit_dataset(started, segments, {0: (seq, data)}, 0)
    assert set(d.problems) == {SensorKind.MAG, SensorKind.GYRO}
    assert "mag axis y saturated" in d.problems[SensorKind.MAG] and "at pose 0" in d.problems[SensorKind.MAG]
    assert "gyro axis z saturated" in d.problems[SensorKind.GYRO]
    assert "during rotation x" in d.problems[SensorKind.GYRO]


def test_a_rail_outside_every_segment_is_no_problem() -> None:
    seq, data = _data()
    data[280, 0:9] = RAILS[1]  # between the static pose and the still window: no segment holds it
    started, segments = _run(data)
    assert unit_dataset(started, segments, {0: (seq, data)}, 0).problems == {}


def test_a_pose_without_samples_is_named() -> None:
    seq, data = _data()
    started, segments = _run(data)
    keep = (seq < 0) | (seq >= 256)  # the static pose's samples never came
    d = unit_dataset(started, segments, {0: (seq[keep], data[keep])}, 0)
    assert d.problems[SensorKind.ACCEL] == "no samples at pose 0"
    assert len(d.accel) == 2  # the still windows are still poses
