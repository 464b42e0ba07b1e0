from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from linecal.inprocess import InProcessLine

# 50x with several stations on 2 cores starves the agents (stretching every segment); 25x keeps them on time.
TIME_SCALE = 25.0


@pytest.fixture
def make_line(tmp_path: Path) -> Iterator[type[InProcessLine]]:
    made: list[InProcessLine] = []

    def make(**kwargs: object) -> InProcessLine:
        line = InProcessLine(tmp_path / "results", **kwargs)  # type: ignore[arg-type]
        made.append(line)
        return line

    yield make  # type: ignore[misc]
    for line in made:
        line.close()
