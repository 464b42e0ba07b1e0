"""The rig checks the console charts per station (``charts.py``): which checks of a calibration record, under
which names, in which units."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RigCheck:
    #: As a record's failed checks name it: ``unit.<check>`` or ``<sensor>.<check>``.
    key: str
    label: str
    unit: str


#: The checks charted, in the order a station's charts show them: the angle each rotation really turned
#: against the commanded one (the gimbal's servos alone: every unit on it sees the same turn), calibrated
#: gravity against the commanded poses, the gyro's noise while still, and the verification's errors at the
#: poses the fit did not use.
RIG_CHECKS = (
    RigCheck("gyro.rotation_angle_x", "rotation angle error, x (turned minus commanded)", "deg"),
    RigCheck("gyro.rotation_angle_y", "rotation angle error, y (turned minus commanded)", "deg"),
    RigCheck("gyro.rotation_angle_z", "rotation angle error, z (turned minus commanded)", "deg"),
    RigCheck("unit.pose_angle_rms", "pose angle error, rms over the poses", "deg"),
    RigCheck("unit.still_gyro_sd", "still gyro noise, worst segment", "deg/s"),
    RigCheck("unit.verify_gravity_angle", "verification: gravity direction error, worst pose", "deg"),
    RigCheck("unit.verify_rotation_angle", "verification: gyro turn error, worst move", "deg"),
)
RIG_CHECK_KEYS = tuple(c.key for c in RIG_CHECKS)
#: The checks whose charts flag a station on the line page by default: the gimbal's own geometry (its servos'
#: turns and poses). The noise and verification charts are judged and marked on the Charts page all the same.
FLAG_CHECKS = ("gyro.rotation_angle_x", "gyro.rotation_angle_y", "gyro.rotation_angle_z", "unit.pose_angle_rms")
