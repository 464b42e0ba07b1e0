"""Which stations are on the bus, and since when one is gone: the solver's own outage is nobody's absence."""

from __future__ import annotations

import pytest

from services.solver.presence import StationPresence


def test_a_station_gone_and_back_and_the_solvers_own_outage(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr("services.solver.presence.time.monotonic", lambda: now[0])
    p = StationPresence()
    assert not p.came("a") and p.arrivals("a") == 1 and p.alive() == ["a"]
    p.left("a")
    now[0] += 5.0
    assert p.gone_for("a") == 5.0 and p.alive() == []
    assert p.came("a") and p.arrivals("a") == 2 and p.gone_for("a") is None  # back: a return
    p.left("a")
    p.bus(False)  # the solver lost its router: nobody's absence counts meanwhile
    now[0] += 60.0
    assert p.gone_for("a") is None
    p.bus(True)
    now[0] += 3.0
    assert p.gone_for("a") == 3.0  # the grace runs from the solver's return
