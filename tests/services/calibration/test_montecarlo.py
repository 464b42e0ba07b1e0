"""The reported standard deviations are the real ones: Monte-Carlo runs of known units (montecarlo.py).

For every case, every parameter's reported sd (RMS over the fits) must be within 10 % of the spread of
its estimates, and the 95 % intervals ``estimate +- 1.96 sd`` must hold the true value in 93-97 % of
the (fit, parameter) pairs of each kind of parameter (gains, cross-axis gains, biases), pooled over
the parameters of that kind. Fixed seed: the run is deterministic, and the tolerances hold with margin
for it (docs/montecarlo.md gives the figures).
"""

from __future__ import annotations

import pytest

from shared.sensor_model import SensorKind
from tests.conftest import SharedFits
from tests.services.calibration.conftest import field_solver_group
from tests.services.calibration.montecarlo import (
    CASES,
    SEED,
    Case,
    Fitters,
    KindFigures,
    figures,
    grid_poses_deg,
    run_case,
)

#: Thousands of fits: in `make test-statistics`, not in `make test` or the quick tier.
pytestmark = pytest.mark.statistics


@pytest.fixture(scope="module")
def fitters(shared_fits: SharedFits) -> Fitters:
    return Fitters(shared_fits.field, shared_fits.gyro)


def _param(case: Case) -> object:
    """A case; the accelerometer's and magnetometer's of one gain model fit on one solver (one worker)."""
    if case.sensor is SensorKind.GYRO:
        return pytest.param(case, id=case.slug)
    return pytest.param(case, id=case.slug, marks=field_solver_group(case.model, len(grid_poses_deg())))


@pytest.fixture(scope="module", params=[_param(c) for c in CASES])
def case_figures(request: pytest.FixtureRequest, fitters: Fitters) -> tuple[Case, list[KindFigures]]:
    case: Case = request.param
    return case, figures(run_case(case, case.fits, SEED, fitters))


def test_reported_sd_matches_the_spread_of_the_estimates(case_figures: tuple[Case, list[KindFigures]]) -> None:
    case, kinds = case_figures
    for k in kinds:
        ratios = dict(zip(k.names, k.sd_ratio.round(3).tolist(), strict=True))
        assert all(0.9 <= r <= 1.1 for r in k.sd_ratio), f"{case.name}, {k.kind}: reported/empirical sd {ratios}"


def test_95_percent_intervals_cover_the_true_value(case_figures: tuple[Case, list[KindFigures]]) -> None:
    case, kinds = case_figures
    for k in kinds:
        assert 0.93 <= k.coverage <= 0.97, f"{case.name}, {k.kind}: 95 % intervals cover {k.coverage:.4f}"
