"""One late Maestro answer costs no move: the driver discards it and asks again. The real ``linecal gimbal``
command and the real driver against a stand-in Maestro on a pty."""

from __future__ import annotations

import logging
from collections.abc import Callable

import pytest

from linecal.cli import main
from stations.sim.pty_server import PtyServer
from stations.sim.world import SimDevice
from tests.stations.maestro_standin import StandInMaestro


def test_a_get_position_answered_half_a_second_late_mid_move_costs_no_move(
        served: Callable[[SimDevice], PtyServer], capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    # the outputs reach their targets over two polls, so the 4th Get Position is the move's second poll's first
    maestro = StandInMaestro(late_query=3, late_s=0.5, ramp_polls=2)
    port = served(maestro).path
    with caplog.at_level(logging.WARNING, logger="linecal.station"):
        code = main(["gimbal", "move", "--port", port, "--pan", "90", "--tilt", "45"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert maestro.late_delivered.is_set()  # the late answer did come, while the driver asked again
    # pan 90 deg = 1620 us, tilt 45 deg = 2032 us
    assert "targets (quarter-us): pan 6480, roll 5984, tilt 8128" in out
    assert any("answered late" in r.getMessage() for r in caplog.records), caplog.text
    assert main(["gimbal", "status", "--port", port]) == 0
    assert "position: pan 90.00 deg, roll 0.00 deg, tilt 45.00 deg" in capsys.readouterr().out
