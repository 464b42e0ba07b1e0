"""The independent checks as named limit checks for a record: each a value, its window and a detail.

The figures come from ``crosscheck.py``; the limits from the product (``shared/limits.py`` CheckLimits).
A check that the data cannot support is reported as not done, with the reason, never as passed.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from services.calibration.crosscheck import (
    Calibration,
    describe_rotation,
    pose_consistency,
    predicted_gravity,
    wrap_deg,
)
from services.calibration.turn import MeasuredTurn
from shared.kinematics import mounting_matrix
from shared.limits import CheckLimits, Window, not_done
from shared.records import LimitCheck, SensorCalibration, SensorResult
from shared.sensor_model import as_gain_matrix
from shared.unit_dataset import Stillness, Timing, UnitDataset

AXES = "xyz"


def calibration_of(result: SensorResult) -> Calibration | None:
    if not isinstance(result, SensorCalibration) or any(g is None for g in result.gain_diagonal()):
        return None
    bias = [0.0 if b is None else b for b in result.bias]
    return as_gain_matrix(np.asarray(result.gain, dtype=float)), np.asarray(bias, dtype=float)


def rotation_checks(turns: Mapping[int, MeasuredTurn | str], commanded: Mapping[int, float],
                    limits: CheckLimits) -> list[LimitCheck]:
    """``rotation_angle_<axis>``, the rig's check: the angle each rotation really turned (measured by the
    accelerometer or the magnetometer, ``rotations.py``) minus the angle the routine commanded. Eq. 7 uses the
    measured angle, so a servo off by more than the limit no longer corrupts the gain: it says the rig needs
    its servos seen to (every unit of the run fails it together)."""
    out = []
    tol = limits.rotation_angle_max_error_deg
    for axis, got in sorted(turns.items()):
        name = f"rotation_angle_{AXES[axis]}"
        r = commanded[axis]
        if isinstance(got, str):
            out.append(not_done(name, f"the turn could not be measured: {got}", "deg"))
            continue
        # A full turn of 360 deg leaves the field where it was: compare the unwrapped angle itself.
        error = got.angle_deg - r if abs(r) >= 180 else wrap_deg(got.angle_deg - r)
        # The limit holds for a field wholly perpendicular to the axis; a field only partly so (the Earth
        # field's horizontal part) turns on a smaller circle, where the same calibration error moves the
        # angle 1/share as much; the measurement's own uncertainty widens it by 3 sd.
        band = tol / got.share + 3 * got.sd_deg
        out.append(Window(low=-band, high=band).check(
            name, error, "deg",
            f"the rig's rotation: turned {got.angle_deg:.3f} deg by the {got.sensor} (sd {got.sd_deg:.3f} deg; "
            f"{got.share:.2f} of the field perpendicular to the axis) against {r:.2f} deg commanded; limit "
            f"{band:.2f} deg. Eq. 7 used the measured angle; a servo out of this limit needs service"))
    return out


def pose_checks(d: UnitDataset, accel: Calibration | None, limits: CheckLimits) -> list[LimitCheck]:
    """``pose_angle_max`` and ``pose_angle_rms``: calibrated gravity against the commanded orientation."""
    if accel is None or len(d.accel) < 3:
        reason = "the accelerometer has no calibration" if accel is None else "fewer than 3 poses"
        return [not_done("pose_angle_max", reason, "deg"), not_done("pose_angle_rms", reason, "deg")]
    K, b = accel
    measured = d.accel @ K.T - b
    pc = pose_consistency(measured, predicted_gravity(d.poses_deg, mounting_matrix(*d.mounting_deg)))
    p = d.poses_deg[pc.worst_pose]
    seat = describe_rotation(pc.rotation)
    detail = (f"worst at pose {pc.worst_pose} (pan {p[0]:g}, roll {p[1]:g}, tilt {p[2]:g} deg); best-fit seat "
              f"rotation {pc.rotation_deg:.2f} deg ({seat}), leaving {pc.residual_rms_deg:.2f} deg rms")
    if pc.worst_deg > limits.pose_angle_max_deg and pc.rotation_deg > 10:
        detail = (f"the unit sits rotated {seat} against the configured mounting {list(d.mounting_deg)}: its axes "
                  f"are not the ones the routine turned; seat it as configured or fix the station's "
                  f"mounting_deg. " + detail)
    return [Window(high=limits.pose_angle_max_deg).check("pose_angle_max", pc.worst_deg, "deg", detail),
            Window(high=limits.pose_angle_rms_max_deg).check("pose_angle_rms", pc.rms_deg, "deg")]


def timing_checks(t: Timing | None, limits: CheckLimits) -> list[LimitCheck]:
    """``sample_period``: the period measured against the station clock relative to the configured one;
    ``segment_time``: the worst segment duration (from its sample count) against the station's prediction."""
    if t is None:
        return [not_done("sample_period", "no timing information"), not_done("segment_time", "no timing", "s")]
    out: list[LimitCheck] = []
    tol = limits.sample_period_max_error_rel
    if t.measured_period_s is None:
        out.append(not_done("sample_period", "the station sent no clock marks with its segments", "relative"))
    else:
        out.append(Window(low=-tol, high=tol).check(
            "sample_period", t.measured_period_s / t.nominal_period_s - 1, "relative",
            f"measured {t.measured_period_s:.9g} s (sd {t.measured_sd_s or 0:.2g} s, {t.marks} clock marks) "
            f"against {t.nominal_period_s:.9g} s configured; eq. 7 uses the measured period"))
    timed = [(s, s.samples * t.period_s - s.expected_s) for s in t.segments if s.expected_s is not None]
    if not timed:
        out.append(not_done("segment_time", "the station predicted no segment durations", "s"))
    else:
        seg, err = max(timed, key=lambda se: abs(se[1]))
        tol_s = limits.segment_time_max_error_s
        out.append(Window(low=-tol_s, high=tol_s).check(
            "segment_time", err, "s",
            f"worst: segment {seg.segment} ({seg.kind}) lasted {seg.samples * t.period_s:.3f} s against "
            f"{seg.expected_s:.3f} s expected from the routine and the servo speeds"))
    return out


def _spread(name: str, items: list[Stillness], sd_counts: list[np.ndarray], gain: np.ndarray, limit: float,
            unit: str) -> LimitCheck:
    """The largest spread of any axis over the segments, in output units with the unit's own gains."""
    values = np.array([np.max(sd * gain) for sd in sd_counts])
    i = int(np.argmax(values))
    return Window(high=limit).check(name, float(values[i]), unit,
                                    f"worst: segment {items[i].segment} ({items[i].kind})")


def _trend(static: list[Stillness], gain: np.ndarray, limit: float) -> LimitCheck:
    """Each static pose's mean rate against the run's bias trend: the bias drifts slowly over a run, a pose
    whose mean rate leaves that trend was moving."""
    x = np.array([s.mid_seq for s in static])
    means = np.array([s.gyro_mean for s in static])
    design = np.column_stack([np.ones_like(x), x - x.mean()])
    coef, *_ = np.linalg.lstsq(design, means, rcond=None)
    resid = np.max(np.abs(means - design @ coef) * gain, axis=1)
    i = int(np.argmax(resid))
    return Window(high=limit).check("still_gyro_rate", float(resid[i]), "deg/s",
                                    f"worst: segment {static[i].segment}, against the run's bias trend")


def stillness_checks(stills: tuple[Stillness, ...], gyro: Calibration | None, accel: Calibration | None,
                     limits: CheckLimits) -> list[LimitCheck]:
    """Every static pose and still window: gyro rate spread, static poses' rates against the run's bias trend,
    accelerometer spread (all in output units, with the unit's own gains)."""
    items = list(stills)
    static = [s for s in items if s.kind == "static"]
    out: list[LimitCheck] = []
    if gyro is None or not items:
        why = "the gyroscope has no calibration" if items else "no static samples"
        out += [not_done("still_gyro_sd", why, "deg/s"), not_done("still_gyro_rate", why, "deg/s")]
    else:
        k = np.abs(np.diag(gyro[0]))
        out.append(_spread("still_gyro_sd", items, [s.gyro_sd for s in items], k, limits.still_gyro_sd_max_dps,
                           "deg/s"))
        out.append(_trend(static, k, limits.still_gyro_rate_max_dps) if len(static) >= 3
                   else not_done("still_gyro_rate", "fewer than 3 static poses", "deg/s"))
    if accel is None or not items:
        why = "the accelerometer has no calibration" if items else "no static samples"
        out.append(not_done("still_accel_sd", why, "m/s^2"))
    else:
        out.append(_spread("still_accel_sd", items, [s.accel_sd for s in items], np.abs(np.diag(accel[0])),
                           limits.still_accel_sd_max_mps2, "m/s^2"))
    return out


def unit_checks(d: UnitDataset, accel: SensorResult, gyro: SensorResult, limits: CheckLimits) -> list[LimitCheck]:
    """The unit-level checks of a line dataset: pose consistency, timing, stillness."""
    acc = calibration_of(accel)
    out = [*pose_checks(d, acc, limits), *timing_checks(d.timing, limits),
           *stillness_checks(d.stillness, calibration_of(gyro), acc, limits)]
    if d.counter is False:
        out.append(not_done("sample_counter", "the device does not number its samples: a sample lost whole "
                                              "cannot be seen (the gyro integral would come out short); give the "
                                              "adapter a counter column if the device has one"))
    return out
