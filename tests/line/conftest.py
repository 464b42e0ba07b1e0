from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from linecal.inprocess import InProcessLine
from services.solver.fitting import BatchFitter, FitSettings
from tests.conftest import free_endpoint

# 50x with several stations on 2 cores starves the agents (stretching every segment); 25x keeps them on time.
TIME_SCALE = 25.0


@pytest.fixture
def make_line(tmp_path: Path, fitter_for: Callable[[FitSettings], BatchFitter]) -> Iterator[type[InProcessLine]]:
    made: list[InProcessLine] = []

    def make(**kwargs: object) -> InProcessLine:
        kwargs.setdefault("endpoint", free_endpoint())
        kwargs.setdefault("fitter_for", fitter_for)
        line = InProcessLine(tmp_path / "results", **kwargs)  # type: ignore[arg-type]
        made.append(line)
        return line

    yield make  # type: ignore[misc]
    for line in made:
        line.close()
