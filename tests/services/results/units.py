"""Store requests as the solver sends them: a unit's record with calibrations and the report's dataset files,
made from a known gain and bias (no fit needed: the results service only files and plots them)."""

from __future__ import annotations

import numpy as np

from shared.records import CalibrationRecord, FitQuality, SensorCalibration, Verdict
from shared.sensor_model import GainModel, SensorKind
from shared.unit_dataset import GyroDataset, UnitDataset
from shared.wire.results import StoreRequest

RATE_HZ = 256.0


def _cal(kind: SensorKind, gain: np.ndarray, bias: np.ndarray, unit: str) -> SensorCalibration:
    q = FitQuality(n_samples=45, rms=0.01, max_abs_residual=0.03, gain_std=[1e-7] * 3, bias_std=[1e-3] * 3,
                   solver_status="Solve_Succeeded", iterations=2, residual_unit=unit)
    return SensorCalibration(sensor=kind, model=GainModel.DIAGONAL, gain=gain.tolist(), bias=bias.tolist(),
                             bias_raw=(bias / gain).tolist(), output_unit=unit, quality=q, verdict=Verdict.PASS)


def store_request(serial: str, run_id: str = "run-1", seed: int = 0, rotation_samples: int = 512) -> StoreRequest:
    rng = np.random.default_rng(seed)
    poses = np.array([(0.0, r, t) for r in range(-180, 181, 45) for t in range(-90, 91, 45)])
    roll, tilt = np.radians(poses[:, 1]), np.radians(poses[:, 2])
    d = np.column_stack([np.sin(tilt), -np.sin(roll) * np.cos(tilt), np.cos(roll) * np.cos(tilt)])
    ka, ba = np.full(3, 6e-4), np.array([0.1, -0.2, 0.05])
    km, bm = np.full(3, 1e-3), np.array([0.01, 0.02, -0.01])
    kg = np.full(3, 0.0153)
    accel = (9.81 * d + ba) / ka + rng.normal(scale=2.0, size=d.shape)
    mag = (d + bm) / km + rng.normal(scale=2.0, size=d.shape)
    gyro = {}
    for axis in range(3):
        raw = rng.normal(scale=3.0, size=(rotation_samples + 2, 3)) + 20.0
        raw[1:-1, axis] += 90.0 / kg[axis]
        gyro[axis] = GyroDataset(axis=axis, raw=raw, angle_deg=180.0, period_s=1 / RATE_HZ, noise_sd=np.full(3, 3.0))
    ds = UnitDataset(unit_serial=serial, slot=0, poses_deg=poses, accel=accel, mag=mag, gyro=gyro, rate_hz=RATE_HZ,
                     ranges={k: None for k in SensorKind})
    record = CalibrationRecord(
        unit_serial=serial, station="g1", line="l", run_id=run_id, slot=0, started_at="2025-01-01T00:00:00",
        ended_at="2025-01-01T00:01:36", routine_name="madgwick-2010", routine_hash="sha256:0", software_version="1",
        solver_version="1", accel=_cal(SensorKind.ACCEL, ka, ba, "m/s^2"), mag=_cal(SensorKind.MAG, km, bm, "1"),
        gyro=_cal(SensorKind.GYRO, kg, np.zeros(3), "deg/s"), verdict=Verdict.PASS)
    return StoreRequest(record=record, files=ds.files())
