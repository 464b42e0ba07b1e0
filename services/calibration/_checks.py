"""Refusals: datasets that cannot give a trustworthy calibration get a reason instead of numbers."""

from __future__ import annotations

import numpy as np

from shared.errors import FitRefusedError
from shared.sensor_model import FloatArray

AXES = "xyz"

#: Smallest spread of the poses across a direction, relative to the largest, before that direction is
#: called unobservable (all poses in one plane leave the plane's normal unexcited). Measured in raw
#: counts, which assumes a sensor's axes have gains within a factor of about 3 (they share one ADC).
MIN_EXCITATION_RATIO = 0.15


def _rows(mask: np.ndarray, limit: int = 8) -> str:
    """Data rows, 1 = the first row after a file's header (as the file readers count them)."""
    idx = np.flatnonzero(mask) + 1
    shown = ", ".join(str(i) for i in idx[:limit])
    return shown + (f" and {len(idx) - limit} more" if len(idx) > limit else "")


def check_samples(raw: FloatArray, what: str, raw_range: tuple[float, float] | None) -> None:
    """Finite, 3 columns, not at the ADC rails."""
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise FitRefusedError(f"{what}: expected rows of 3 raw values (x, y, z), got shape {raw.shape}")
    bad = ~np.all(np.isfinite(raw), axis=1)
    if bad.any():
        raise FitRefusedError(
            f"{what}: {int(bad.sum())} row(s) hold NaN or infinite values (data rows {_rows(bad)}); "
            "expected finite raw counts. Remove those rows or repeat the measurement."
        )
    if raw_range is not None:
        low, high = raw_range
        for a in range(3):
            sat = (raw[:, a] <= low) | (raw[:, a] >= high)
            if sat.any():
                raise FitRefusedError(
                    f"{what}: axis {AXES[a]} is saturated at the ADC rails [{low:g}, {high:g}] in "
                    f"{int(sat.sum())} row(s) (data rows {_rows(sat)}); a clipped value carries no gain "
                    "information. Lower the sensor range setting or the rotation rate."
                )


def check_pose_count(n: int, n_params: int, what: str) -> None:
    if n < n_params:
        raise FitRefusedError(
            f"{what}: {n} pose(s) for {n_params} unknown parameters; expected at least {n_params}. "
            "Add orientations to the routine."
        )


def excitation(raw: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Spread of the poses along their principal directions, relative to the largest (B, 3), and the
    directions (B, 3, 3), rows. Eq. 6 needs the full range of orientations: a small ratio means all
    poses lie in (or near) one plane and the plane's normal is unobservable."""
    wsum = weights.sum(axis=1)
    mu = np.einsum("bn,bnk->bk", weights, raw) / wsum[:, None]
    centred = (raw - mu[:, None, :]) * np.sqrt(weights)[:, :, None]
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)
    top = np.where(sing[:, :1] > 0, sing[:, :1], 1.0)
    return sing / top, vt


def unexcited(ratio: FloatArray, directions: FloatArray, what: str) -> FitRefusedError | None:
    """The refusal for one unit whose poses leave an axis unexcited, or None."""
    for k in range(3):
        if ratio[k] < MIN_EXCITATION_RATIO:
            axis = AXES[int(np.argmax(np.abs(directions[k])))]
            normal = np.round(directions[k], 2).tolist()
            return FitRefusedError(
                f"{what}: axis {axis} is not excited: the poses hardly spread along direction {normal} "
                f"(spread ratio {ratio[k]:.3f} < {MIN_EXCITATION_RATIO}), as when all poses lie in one "
                f"plane, so the gain and bias of {axis} are unobservable. Add orientations that turn the "
                f"{axis} axis towards and away from the field."
            )
    return None


def check_gyro_rotation(raw: FloatArray, axis: int, what: str) -> None:
    """A rotation file: stationary means as first and last rows around a real rotation."""
    if raw.shape[0] < 3:
        raise FitRefusedError(
            f"{what}: {raw.shape[0]} row(s); expected a stationary mean, the rotation samples and a "
            "stationary mean (at least 3 rows)."
        )
    # The axis that turned most, by the bias-free integral of each axis: a file of another axis's rotation
    # would otherwise give a meaningless gain (e.g. -594 for a y fit of an x rotation).
    turned = np.abs((raw[1:-1] - 0.5 * (raw[0] + raw[-1])).sum(axis=0))
    biggest = int(np.argmax(turned))
    if biggest != axis and turned[biggest] > 3 * turned[axis]:
        raise FitRefusedError(
            f"{what}: the file rotates about {AXES[biggest]}, not {AXES[axis]} (the {AXES[biggest]} rate integrates "
            f"to {turned[biggest] / max(turned[axis], 1e-12):.0f}x the {AXES[axis]} one). For a file, give the axis it "
            f"turned about (--axis {AXES[biggest]}) or the {AXES[axis]} rotation's file; on the line, the unit is "
            "not seated as the station's mounting says, or the routine turns another axis than it names."
        )
    u = raw[:, axis]
    start, end = u[0], u[-1]
    swing = float(np.max(np.abs(u[1:-1] - 0.5 * (start + end))))
    if swing == 0 or abs(start - end) > 0.05 * swing:
        raise FitRefusedError(
            f"{what}: the first and last rows ({start:g}, {end:g} on axis {AXES[axis]}) are not stationary "
            f"means around the rotation (they differ by more than 5 % of the peak rate {swing:g}); "
            "expected the mean of a still period before and after the rotation as first and last rows."
        )
