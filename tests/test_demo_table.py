"""The demo's summary table: every number column says its unit."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from linecal.demo_cli import _summary
from shared.records import Verdict


def test_the_accel_rms_column_says_its_unit(capsys: pytest.CaptureFixture[str]) -> None:
    k = SimpleNamespace(K=np.diag([6e-4, 6e-4, 6e-4]))
    truth = SimpleNamespace(accel=k, gyro=k, mag=k)
    line = SimpleNamespace(results=None, stations={"g1": SimpleNamespace(world=SimpleNamespace(truth={0: truth}))})
    unit = SimpleNamespace(unit_serial="U1", slot=0, accel_gain=[6e-4] * 3, gyro_gain=[6e-4] * 3,
                           mag_gain=[6e-4] * 3, accel_rms=0.0123, verdict=Verdict.PASS)
    report = SimpleNamespace(status="filed", units=[unit])
    passed, _ = _summary(line, ["g1"], {}, {"g1": report}, 1)
    assert passed == {("g1", 0): True}
    header, row = capsys.readouterr().out.strip().splitlines()[:2]
    title = "accel rms (m/s^2)"
    assert title in header
    end = header.index(title) + len(title)
    assert row[:end].endswith("0.0123")  # the figure sits under its column, right-aligned
