"""What ``linecal routine design`` is given (the station, the options) and what it gives back."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pydantic import Field

from shared.frozen import Frozen
from shared.product import Product
from shared.site import Site
from stations.gimbal import GimbalConfig
from stations.gimbal_travel import ServoTiming
from stations.routine import Routine, SensorNoise


class DesignOptions(Frozen):
    """What the design aims at and the floors it keeps."""

    #: Every parameter's U = 2u within ``margin`` x the product's ceiling (predicted ratio u / ceiling within
    #: margin / 2).
    margin: float = Field(default=0.8, gt=0, le=1)
    #: Shortest dwell of a static pose and still window of a rotation: the station's stillness checks and the
    #: per-pose noise the record measures need samples (64 at 256 Hz).
    min_dwell_s: float = Field(default=0.25, gt=0)
    min_still_s: float = Field(default=0.25, gt=0)
    #: Residual degrees of freedom of each field fit beyond its 9 parameters: the record's misfit test and
    #: its Student widening need some (the widening is infinite at 2 and 1.22x at 6).
    min_dof: int = Field(default=6, ge=3)
    #: Candidate poses: every pan, roll and tilt on this grid (deg), within the axes' ranges.
    grid_deg: float = Field(default=45.0, gt=0, le=90)
    #: The rotations' angle (deg): the measured turn's uncertainty is relative to it.
    rotation_deg: float = Field(default=180.0, ge=45, le=360)
    #: Rotation chains completed with static poses, and of those the structures the prediction times.
    chains: int = Field(default=24, ge=1)
    structures: int = Field(default=3, ge=1)
    verify_poses: int = Field(default=4, ge=2, le=4)
    verify_dwell_s: float = Field(default=0.25, gt=0)
    #: The verification's moves turn at least this much (deg); its poses keep this far from every fit pose.
    verify_move_deg: float = Field(default=45.0, gt=0)
    verify_separation_deg: float = Field(default=10.0, ge=5.0)
    verify_fit_wait_s: float = Field(default=300.0, gt=0)
    #: Settle detection: window (s) and the gyro spread that counts as still (None: 2.25 x the gyro's white
    #: noise, the shipped fast routine's 0.25 deg/s against 0.11).
    settle_window_s: float = Field(default=0.05, gt=0)
    settle_gyro_sd_max_dps: float | None = Field(default=None, gt=0)
    #: Each lengthening multiplies a dwell by ``grow``; the shortening after it by ``shrink``; every time is
    #: then rounded up to ``round_s``.
    grow: float = Field(default=1.5, gt=1)
    shrink: float = Field(default=0.85, gt=0, lt=1)
    round_s: float = Field(default=0.05, gt=0)
    name: str = "designed"


@dataclass(frozen=True)
class DesignInputs:
    """The station the routine is designed for."""

    gimbal: GimbalConfig
    noise: SensorNoise
    site: Site | None
    product: Product
    slots: int = 1
    servos: ServoTiming | None = None


@dataclass
class Design:
    routine: Routine
    #: ``routine_prediction`` of the routine (its verification included).
    prediction: dict[str, Any]
    #: Seconds of the cycle: moves between poses, the rotations' moves, dwells, still windows, verification.
    breakdown: dict[str, float]
    #: What bounds the cycle, in sentences: the binding parameter and what was lengthened for it, the longest
    #: move.
    bounds: list[str]
    target_ratio: float
    structures: int
    options: DesignOptions
    log: list[str] = field(default_factory=list)
