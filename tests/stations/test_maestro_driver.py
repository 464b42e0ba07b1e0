"""The real driver over a pty against the fake Maestro that parses the real protocol."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from linecal.cli import main
from shared.errors import DeviceError
from shared.wire.messages import Pose
from stations.clock import ScaledClock
from stations.gimbal import AngleOutOfRangeError, Gimbal, GimbalConfig
from stations.maestro import protocol as p
from stations.maestro.driver import MaestroDriver
from stations.sim.maestro_fake import FakeMaestro
from stations.sim.physics import GimbalPhysics
from stations.sim.pty_server import PtyServer


@pytest.fixture
def fake() -> Iterator[tuple[FakeMaestro, PtyServer]]:
    clock = ScaledClock(20.0)
    fake = FakeMaestro(GimbalPhysics(clock, GimbalConfig(), 256.0))
    with PtyServer(fake) as pty:
        yield fake, pty


def test_set_target_and_get_position_over_a_pty(fake: tuple[FakeMaestro, PtyServer]) -> None:
    _, pty = fake
    driver = MaestroDriver(pty.path)
    driver.set_speed(1, 0)
    driver.set_target(1, 6480)
    assert driver.get_position(1) == 6480  # speed 0: the Maestro output jumps
    assert driver.get_errors() == []
    driver.close()


def test_pololu_protocol_device_number(fake: tuple[FakeMaestro, PtyServer]) -> None:
    maestro, pty = fake
    driver = MaestroDriver(pty.path, device=12)
    driver.set_target(0, 5000)
    driver.get_position(0)  # a reply means the command before it was read
    assert (p.SET_TARGET, bytes([0, 5000 & 0x7F, 5000 >> 7])) in maestro.commands_seen
    other = MaestroDriver(pty.path, device=13, timeout_s=0.05)
    with pytest.raises(DeviceError, match="0 of 2 reply bytes to Get Position"):
        other.get_position(0)  # nobody answers to device 13
    driver.close()
    other.close()


def test_error_bits_are_decoded(fake: tuple[FakeMaestro, PtyServer]) -> None:
    _, pty = fake
    driver = MaestroDriver(pty.path)
    driver._serial.write(bytes([0x33]))  # garbage on the line
    assert driver.get_errors() == ["serial_protocol_error"]
    assert driver.get_errors() == []  # reading clears them
    driver.close()


def test_a_maestro_that_stops_answering_times_out_with_port_and_command(fake: tuple[FakeMaestro, PtyServer]) -> None:
    maestro, pty = fake
    driver = MaestroDriver(pty.path, timeout_s=0.05)
    maestro.hang()
    with pytest.raises(DeviceError) as err:
        driver.get_position(2)
    assert pty.path in str(err.value) and "Get Position" in str(err.value)
    driver.close()


def test_angles_outside_the_range_are_refused_not_clamped(fake: tuple[FakeMaestro, PtyServer]) -> None:
    maestro, pty = fake
    driver = MaestroDriver(pty.path)
    gimbal = Gimbal(GimbalConfig(), driver, ScaledClock(20.0))
    with pytest.raises(AngleOutOfRangeError, match=r"tilt angle 95 deg is outside the axis range -90\.\.90"):
        gimbal.command(Pose(tilt_deg=95))
    assert not maestro.commands_seen  # nothing moved
    driver.close()


def test_move_waits_for_position_then_settles(fake: tuple[FakeMaestro, PtyServer]) -> None:
    maestro, pty = fake
    clock = maestro.physics.clock
    gimbal = Gimbal(GimbalConfig(), MaestroDriver(pty.path), clock)
    gimbal.configure()
    t0 = clock.now()
    reached = gimbal.move(Pose(roll_deg=90))
    assert reached.roll_deg == pytest.approx(90.0)
    # 90 deg at the HS-785HB ramp (~109 deg/s) takes most of a second of gimbal time
    assert clock.now() - t0 > 0.8
    gimbal.servos.close()


def test_cli_gimbal_move_pan_90_sends_the_default_mapping(fake: tuple[FakeMaestro, PtyServer],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    maestro, pty = fake
    assert main(["gimbal", "move", "--port", pty.path, "--pan", "90"]) == 0
    # pan -180..180 deg over 1248..1744 us: 90 deg is 1620 us = 6480 quarter-us
    assert (p.SET_TARGET, bytes([0, 6480 & 0x7F, 6480 >> 7])) in maestro.commands_seen
    assert "pan 6480" in capsys.readouterr().out
    assert main(["gimbal", "status", "--port", pty.path]) == 0
    assert "pan 90.00 deg" in capsys.readouterr().out
