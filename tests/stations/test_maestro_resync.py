"""The Maestro driver resynchronises: a late answer, or bytes left on the port, never become the answer to
another query; a port where no Maestro answers (or an IMU streams) says so. Real driver, real bytes, ptys."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable

import pytest

from linecal.cli import main
from shared.errors import DeviceError
from shared.wire.messages import Pose
from stations.clock import ScaledClock
from stations.gimbal import Gimbal, GimbalConfig
from stations.maestro.driver import MaestroDriver
from stations.sim.pty_server import PtyServer
from stations.sim.world import SimDevice
from tests.stations.maestro_standin import HOME_QUS, StandInMaestro, StreamingImu


def test_a_late_answer_is_never_taken_for_the_next_query(served: Callable[[SimDevice], PtyServer]) -> None:
    maestro = StandInMaestro(late_query=0)  # holds its first answer until the next query comes
    driver = MaestroDriver(served(maestro).path, timeout_s=0.2)
    driver.set_target(0, 6000)
    driver.set_target(1, 6480)
    # no answer in time: asked again, the held 6480 arrives in front of the new one and is discarded
    assert driver.get_position(1) == 6480
    assert maestro.held_once.is_set() and driver.late_answers == 1 and driver.stale_bytes == 2
    # channel 0 reads its own 6000, not a shifted answer
    assert driver.get_position(0) == 6000 and driver.get_position(1) == 6480
    # and a move completes instead of timing out on shifted answers
    gimbal = Gimbal(GimbalConfig(settle_s=0.0, move_timeout_s=5.0), driver, ScaledClock(1.0))
    assert gimbal.move(Pose(roll_deg=90)).roll_deg == pytest.approx(90.0)
    driver.close()


def test_bytes_left_on_the_port_by_an_earlier_process_are_cleared(served: Callable[[SimDevice], PtyServer]) -> None:
    maestro = StandInMaestro(late_query=0, release_on_next=False)
    pty = served(maestro)
    first = MaestroDriver(pty.path, timeout_s=0.1)
    first.set_target(1, 6480)
    with pytest.raises(DeviceError):
        first.get_position(1)
    first.close()
    maestro.release()  # the late answer lands on the port with nobody reading it
    assert maestro.delivered.wait(5)
    second = MaestroDriver(pty.path, timeout_s=0.2)
    assert second.get_position(0) == HOME_QUS
    assert second.get_position(1) == 6480
    second.close()


def test_an_answer_longer_than_asked_is_refused(served: Callable[[SimDevice], PtyServer]) -> None:
    driver = MaestroDriver(served(StandInMaestro(extra_bytes=b"\x07")).path, timeout_s=0.2)
    with pytest.raises(DeviceError, match="more bytes than"):
        driver.get_position(0)
    driver.close()


def test_a_port_where_nothing_answers_says_so(served: Callable[[SimDevice], PtyServer],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    maestro = StandInMaestro()
    maestro.answering = False
    assert main(["gimbal", "status", "--port", served(maestro).path]) == 2
    err = capsys.readouterr().err.strip()
    assert "no Maestro answers" in err and "\n" not in err


@pytest.mark.parametrize("action", [["status"], ["move", "--pan", "90"]])
def test_an_imu_port_is_not_taken_for_a_maestro(served: Callable[[SimDevice], PtyServer], action: list[str],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["gimbal", *action, "--port", served(StreamingImu()).path]) == 2
    out, err = capsys.readouterr()
    assert "position:" not in out
    err = err.strip()
    assert "not a Maestro" in err and "\n" not in err


def _linecal(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "linecal", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("release_on_next", [True, False], ids=["answered-with-the-next-query", "left-on-the-port"])
def test_after_a_late_answer_new_processes_read_the_right_positions(
        served: Callable[[SimDevice], PtyServer], release_on_next: bool) -> None:
    maestro = StandInMaestro(late_query=0, release_on_next=release_on_next)
    port = served(maestro).path
    first = _linecal("gimbal", "status", "--port", port)
    if release_on_next:  # asked again, the late answer comes with the next one: discarded, the next taken
        assert first.returncode == 0, first.stdout + first.stderr
        assert "answered late 1 time(s)" in first.stdout and "pan 2.90 deg" in first.stdout
    else:  # never answered in this process: the answers after it cannot be told from it
        assert first.returncode == 2, first.stdout + first.stderr
        assert port in first.stderr and "Get Position" in first.stderr and "Traceback" not in first.stderr
        assert "answered late" in first.stderr
        maestro.release()
        assert maestro.delivered.wait(5)
    moved = _linecal("gimbal", "move", "--port", port, "--pan", "90")
    assert moved.returncode == 0, moved.stdout + moved.stderr
    assert "pan 6480" in moved.stdout and "pan 90.00 deg" in moved.stdout
    status = _linecal("gimbal", "status", "--port", port)
    assert status.returncode == 0, status.stdout + status.stderr
    assert "pan 90.00 deg" in status.stdout


def test_a_device_number_outside_the_protocol_is_a_configuration_error(
        served: Callable[[SimDevice], PtyServer], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["gimbal", "status", "--port", served(StandInMaestro()).path, "--device", "200"]) == 2
    assert "device number 200 is outside 0..127" in capsys.readouterr().err


def test_a_position_beyond_14_bits_is_not_a_maestro_answer(served: Callable[[SimDevice], PtyServer]) -> None:
    maestro = StandInMaestro()
    driver = MaestroDriver(served(maestro).path, timeout_s=0.2)
    maestro.positions[3] = 0x3FFF  # the longest target a Maestro holds
    assert driver.get_position(3) == 0x3FFF
    maestro.positions[3] = 0x4000
    with pytest.raises(DeviceError, match="not a Maestro"):
        driver.get_position(3)
    driver.close()
