"""Orientation of the sensor on the gimbal: world <- pan (z) <- roll (x) <- tilt (y) <- mounting <- sensor.

World frame: x north, y west, z up. At pan = roll = tilt = 0 with the identity mounting, the sensor
axes are the world axes, so roll turns the sensor about its x axis, tilt about its y axis and pan about
its z axis: the three gyro rotations of the routine.
"""

from __future__ import annotations

import numpy as np

from shared.sensor_model import FloatArray


def rot_x(deg: float) -> FloatArray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> FloatArray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(deg: float) -> FloatArray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def mounting_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> FloatArray:
    """Sensor-to-tilt-platform rotation from fixed-axis angles (x, then y, then z)."""
    return rot_z(yaw_deg) @ rot_y(pitch_deg) @ rot_x(roll_deg)


def sensor_to_world(pan_deg: float, roll_deg: float, tilt_deg: float, mounting: FloatArray) -> FloatArray:
    return rot_z(pan_deg) @ rot_x(roll_deg) @ rot_y(tilt_deg) @ mounting


def pose_angle_deg(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """The angle between two gimbal poses (pan, roll, tilt in degrees): the rotation from one to the other,
    the same for any mounting (it multiplies both from the right)."""
    Ra = sensor_to_world(*a, np.eye(3))
    Rb = sensor_to_world(*b, np.eye(3))
    c = (float(np.trace(Ra.T @ Rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(max(-1.0, min(1.0, c)))))


def body_rate_dps(pan_deg: float, roll_deg: float, pan_dps: float, roll_dps: float, tilt_dps: float,
                  R_world_sensor: FloatArray) -> FloatArray:
    """Angular velocity of the sensor in its own frame (deg/s) from the joint angles and rates."""
    Rz = rot_z(pan_deg)
    w_world = np.array([0.0, 0.0, pan_dps]) + Rz @ np.array([roll_dps, 0.0, 0.0]) \
        + Rz @ rot_x(roll_deg) @ np.array([0.0, tilt_dps, 0.0])
    return np.asarray(R_world_sensor.T @ w_world, dtype=float)
