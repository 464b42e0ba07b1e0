"""Independent units of an imperfect rig, through the file path: ``linecal fit`` on the files the line wrote.

The rig's potentiometers make every 180 deg rotation turn 180 +- 0.3 deg (the files' ``ax..mz`` columns
show the real turn, ``target_deg`` says 180). ``linecal fit gyro`` must still give each gain within 2e-4
rms of the truth with a ``gain_std`` that covers its error, and ``linecal fit accel|mag --model full`` on
the same units' ``accelMagData.csv`` an honest ``u`` for every class (>= 90 % within 2u, sd(error/u) in
[0.4, 1.5]: 16 units are too few for the sample's narrower windows)."""

from __future__ import annotations

import csv
import json

import pytest

from linecal.cli import main
from shared.datasets import ACCEL_MAG_FILE, GYRO_FILES
from tests.honesty.conftest import World
from tests.honesty.metrics import (
    GYRO_DEMO_SD_Z_MAX,
    GYRO_DEMO_WITHIN_2U_MIN,
    Entries,
    add_sensor,
    class_names,
    class_table,
    fitted_from_json,
    ordered_stats,
    stats,
)
from tests.honesty.world import RIG

pytestmark = pytest.mark.honesty

GAIN_RMS_MAX = 2e-4
WITHIN_MIN = 0.90
SD_Z = (0.4, 1.5)


def _fit(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict[str, object]:
    """``linecal ARGV --json``: its one JSON object (exit 0 PASS, 1 FAIL, 3 UNRATED; 2 is a refusal)."""
    capsys.readouterr()
    code = main([*argv, "--json"])
    out = capsys.readouterr().out
    doc = json.loads(next(line for line in reversed(out.splitlines()) if line.startswith("{")))
    assert code in (0, 1, 3), f"linecal {' '.join(argv)} exited {code}: {doc}"
    return dict(doc)


def _column(path: object, name: str) -> list[float]:
    with open(str(path), newline="") as f:
        return [float(row[name]) for row in csv.DictReader(f)]


def test_the_rigs_rotations_miss_180_deg_by_about_0_3_deg(world: World) -> None:
    assert len(world.rig) == RIG.units
    for u in world.rig:
        for axis in "xy":  # gravity measures the horizontal axes' turns to a few hundredths of a degree
            check = next(c for c in u.record.gyro.checks if c.name == f"rotation_angle_{axis}")  # type: ignore[union-attr]
            assert check.value is not None and 0.2 <= abs(check.value) <= 0.4, (u.serial, check)
        for name in GYRO_FILES.values():
            assert set(_column(u.record_dir / name, "target_deg")) == {180.0}


def _gyro_entries(world: World, capsys: pytest.CaptureFixture[str]) -> Entries:
    found: dict[str, Entries] = {}
    for u in world.rig:
        files = [str(u.record_dir / GYRO_FILES[a]) for a in range(3)]
        doc = _fit(capsys, ["fit", "gyro", "--x", files[0], "--y", files[1], "--z", files[2]])
        add_sensor(found, u.serial, "gyro", fitted_from_json(doc), u.truth.gyro.K, u.gyro_bias_measurand)
    return found[class_names("gyro")[0]]


def test_linecal_fit_gyro_on_the_rigs_files(world: World, capsys: pytest.CaptureFixture[str]) -> None:
    e = _gyro_entries(world, capsys)
    rows = [stats(e, axis) for axis in range(3)] + [stats(e)]
    table = class_table(rows, (WITHIN_MIN, 1.0), (0.0, GYRO_DEMO_SD_Z_MAX))
    pooled = rows[-1]
    failures = [f"{r.name}: rms error {r.rms_error:.3g} > {GAIN_RMS_MAX:g}" for r in rows
                if not r.rms_error <= GAIN_RMS_MAX]
    if not pooled.within_2u >= GYRO_DEMO_WITHIN_2U_MIN:
        failures.append(f"gain_std covers {pooled.within_2u:.3f} of the errors within 2u (< {WITHIN_MIN})")
    if not pooled.sd_z <= GYRO_DEMO_SD_Z_MAX:
        failures.append(f"sd(error/u) {pooled.sd_z:.3g} > {GYRO_DEMO_SD_Z_MAX}")
    assert not failures, "linecal fit gyro on the rig's files:\n" + "\n".join(failures) + "\n\n" + table


def _field_entries(world: World, capsys: pytest.CaptureFixture[str], sensor: str) -> dict[str, Entries]:
    found: dict[str, Entries] = {}
    for u in world.rig:
        m = u.environment.gravity_mps2 if sensor == "accel" else u.environment.field_magnitude
        doc = _fit(capsys, ["fit", sensor, str(u.record_dir / ACCEL_MAG_FILE), "--model", "full", "--field", f"{m!r}"])
        truth = getattr(u.truth, sensor)
        add_sensor(found, u.serial, sensor, fitted_from_json(doc), truth.K, truth.b)
    return found


@pytest.mark.parametrize("sensor", ["accel", "mag"])
def test_linecal_fit_full_model_on_the_rigs_files(world: World, capsys: pytest.CaptureFixture[str],
                                                  sensor: str) -> None:
    rows = ordered_stats(_field_entries(world, capsys, sensor))
    assert set(rows) == set(class_names(sensor)), "the full model states gains, cross-axis gains and biases"
    table = class_table(rows.values(), (WITHIN_MIN, 1.0), SD_Z)
    failures = [f"{name}: {'; '.join(f)}" for name, r in rows.items() if (f := r.failures((WITHIN_MIN, 1.0), SD_Z))]
    assert not failures, f"linecal fit {sensor} --model full on the rig's files:\n" + "\n".join(failures) + \
        "\n\n" + table

