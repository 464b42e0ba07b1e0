"""The chaos soak: every test here carries the ``soak`` marker (``make test-soak`` runs it, ``make test`` leaves
it out) and files its table in pytest's cache (``python -m tests.soak.table``)."""

from __future__ import annotations

from pathlib import Path

import pytest

#: Where the soak's table is kept in pytest's cache (``.pytest_cache/v/`` + this).
CACHE_KEY = "linecal/soak/table"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.soak)
