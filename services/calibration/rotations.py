"""Eq. 7's inputs for a unit: each rotation with the angle it really turned, measured where a field can.

The accelerometer measures a rotation about a horizontal axis (gravity turns), the magnetometer the one
about the vertical (the Earth field's horizontal part turns; a larger uncertainty). Where neither can (no
field columns, no calibration, a rotation about an axis near both fields) the commanded angle stands,
with the rig's stated accuracy as its uncertainty: the record says which it was, rotation by rotation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from services.calibration.crosscheck import rotation_angle
from services.calibration.gyro import GyroRotation
from services.calibration.turn import AxisReference, FieldCalibration, MeasuredTurn, measure_turn
from shared.sensor_model import FloatArray
from shared.unit_dataset import GyroDataset, Stillness

AXES = "xyz"


@dataclass(frozen=True)
class RigAccuracy:
    """What the rig promises where the unit cannot measure it: the standard uncertainty of a commanded
    rotation angle and of the direction of the axis it turns about (deg)."""

    angle_sd_deg: float = 0.3
    axis_sd_deg: float = 0.3


def _from_trace(g: GyroDataset, rig: RigAccuracy) -> MeasuredTurn | str:
    """Without a calibration: the field's trace in the rotation's plane, centred and scaled by an ellipse
    fit; its bootstrap sd is the angle's uncertainty (a half turn leaves the centre poorly determined)."""
    assert g.field_raw is not None
    got = rotation_angle(g.field_raw, g.axis)
    if isinstance(got, str):
        return got
    if not np.isfinite(got.sd_deg):
        return f"the {got.sensor} trace's ellipse fit gives no uncertainty"
    n = np.eye(3)[g.axis]
    return MeasuredTurn(got.angle_deg, got.sd_deg, 0.0, f"{got.sensor} trace (no calibration)", got.perpendicular,
                        n, np.radians(rig.axis_sd_deg) ** 2 * (np.eye(3) - np.outer(n, n)))


def measure(g: GyroDataset, accel: FieldCalibration | None, mag: FieldCalibration | None,
            rig: RigAccuracy | None = None) -> MeasuredTurn | str:
    """The turn of one rotation dataset by the accelerometer, else the magnetometer, or why neither can;
    with neither calibrated, by the field's trace alone."""
    if g.field_raw is None:
        return "the rotation dataset has no accelerometer and magnetometer columns (ax..mz)"
    if accel is None and mag is None:
        return _from_trace(g, rig or RigAccuracy())
    why = []
    reference: AxisReference | None = None
    for name, cols, cal in (("accel", slice(0, 3), accel), ("mag", slice(3, 6), mag)):
        if cal is None:
            why.append(f"the {name} has no calibration")
            continue
        still_sd = g.field_still_sd[:, cols] if g.field_still_sd is not None else None
        got = measure_turn(g.field_raw[:, cols], g.axis, name, cal, g.still_counts, still_sd, reference)
        if isinstance(got, MeasuredTurn):
            return got
        why.append(got)
        if name == "accel":
            # gravity does not turn about this axis: it lies along it, and gives the axis to the magnetometer
            counts = np.asarray(g.still_counts or (1, 1), dtype=float)[:, None]
            sd = still_sd if still_sd is not None else np.full((2, 3), np.nan)
            reference = AxisReference(g.field_raw[[0, -1], 0:3], cal, sd / np.sqrt(counts))
    return "; ".join(why)


def eq7_rotations(gyro: Mapping[int, GyroDataset], accel: FieldCalibration | None, mag: FieldCalibration | None,
                  rig: RigAccuracy) -> tuple[dict[int, GyroRotation], dict[int, MeasuredTurn | str]]:
    """Every rotation as eq. 7 takes it (``r`` measured where it can be) and what each measurement gave."""
    rotations: dict[int, GyroRotation] = {}
    turns: dict[int, MeasuredTurn | str] = {}
    for axis, g in sorted(gyro.items()):
        got = measure(g, accel, mag, rig)
        turns[axis] = got
        common = {"noise_sd": g.noise_sd, "still_counts": g.still_counts, "period_sd_s": g.period_sd_s}
        if isinstance(got, MeasuredTurn):
            source = (f"measured by the {got.sensor} ({got.angle_deg:.3f} deg, commanded {g.angle_deg:.3f})")
            rotations[axis] = GyroRotation(g.raw, got.angle_deg, g.period_s, angle_sd_deg=got.sd_deg,
                                           angle_source=source, axis_vector=got.axis_vector,
                                           axis_cov=got.axis_cov, **common)  # type: ignore[arg-type]
        else:
            source = f"commanded, to the rig's {rig.angle_sd_deg:g} deg: not measured ({got})"
            rotations[axis] = GyroRotation(g.raw, g.angle_deg, g.period_s, angle_sd_deg=rig.angle_sd_deg,
                                           angle_source=source, axis_sd_rad=float(np.radians(rig.axis_sd_deg)),
                                           **common)  # type: ignore[arg-type]
    return rotations, turns


def bias_track(stillness: Sequence[Stillness], period_s: float) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """The gyro's still means over the run (times in s, raw means, their noise) for eq. 8's curvature term."""
    rows = [s for s in stillness if s.samples >= 2]
    if len(rows) < 4:
        return None
    t = np.array([s.mid_seq * period_s for s in rows])
    means = np.array([s.gyro_mean for s in rows], dtype=float)
    sems = np.array([np.asarray(s.gyro_sd) / np.sqrt(s.samples) for s in rows], dtype=float)
    return t, means, sems
