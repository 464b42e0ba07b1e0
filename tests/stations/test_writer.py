"""Writing a unit's calibration through the product's writer: the simulated product's entry point through
the real adapters (on ``linecalsim://`` and on a pty) with the slot's reader running, and a writer command
(a small Python program) that opens the pty itself while the station has closed the port."""

from __future__ import annotations

import contextlib
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from shared.errors import ConfigError, LinecalError
from shared.product import OutputLsb, Writer, builtin_product
from shared.wire.results import UnitParameters
from stations.gimbal import GimbalConfig
from stations.imu.base import ImuSource
from stations.imu.config import open_imu
from stations.imu.framed import FrameFormat
from stations.imu.line import LineFormat
from stations.reader import SlotReader
from stations.sim import calregister as cr
from stations.sim.imu_fake import FakeImu
from stations.sim.pty_server import PtyServer
from stations.sim.truth import UnitSpread
from stations.sim.unit_writer import write_calibration
from stations.sim.world import SimConfig, SimDevice, SimWorld
from stations.writer import SourcePort, write_unit
from tests.stations.conftest import ManualClock
from tests.stations.test_calregister import _twins, parameters_of, skewed_parameters

SIM_WRITER = builtin_product("sim-imu").writer
ACCEL_COUNTS = 9.81 / cr.ACCEL_LSB_MPS2  # gravity in calibrated counts


@pytest.fixture
def sim_world(manual_clock: ManualClock) -> Iterator[Callable[[LineFormat | FrameFormat], SimWorld]]:
    made: list[SimWorld] = []

    def make(adapter: LineFormat | FrameFormat) -> SimWorld:
        w = SimWorld(f"writer{len(made)}", SimConfig(seed=4, spread=UnitSpread(rate_error_sd_ppm=0.0)),
                     GimbalConfig(), {0: adapter}, manual_clock).register()
        made.append(w)
        return w

    yield make
    for w in made:
        w.unregister()


def _reader(source: ImuSource, clock: ManualClock) -> SlotReader:
    reader = SlotReader("st", 0, source, lambda *a: None, clock, 64, lambda reason: None)
    reader.start()
    return reader


def _accel_counts(reader: SlotReader, clock: ManualClock, w: SimWorld) -> float:
    """The mean accelerometer vector's length over the next second of samples, in output counts."""
    clock.advance(0.1)
    _mark_until(reader, w.imus[0].next_seq_at(w.physics.present_s()))  # what came before
    clock.advance(1.0)
    count, mean = _mark_until(reader, w.imus[0].next_seq_at(w.physics.present_s()))
    assert count >= 250
    return float(np.linalg.norm(mean[0:3]))


def _mark_until(reader: SlotReader, seq: int, timeout_s: float = 10.0) -> tuple[int, np.ndarray]:
    """Samples up to ``seq`` (a pty delivers them a little later): their count and mean."""
    deadline = time.monotonic() + timeout_s
    count, total = 0, np.zeros(9)
    while True:
        next_seq, stats = reader.mark()
        count += stats.count
        total += stats.mean * stats.count
        if next_seq >= seq:
            return count, total / max(count, 1)
        assert time.monotonic() < deadline, f"samples up to {seq} did not arrive within {timeout_s} s"
        threading.Event().wait(0.002)


@pytest.mark.parametrize("adapter", [LineFormat(), FrameFormat()], ids=["line", "framed"])
@pytest.mark.parametrize("via", ["linecalsim", "pty"])
def test_the_sim_products_entry_point_writes_the_unit_through_the_real_adapter(
        adapter: LineFormat | FrameFormat, via: str, sim_world: Callable[[LineFormat | FrameFormat], SimWorld],
        manual_clock: ManualClock, served: Callable[[SimDevice], PtyServer]) -> None:
    w = sim_world(adapter)
    port = f"linecalsim://{w.name}/imu0" if via == "linecalsim" else served(w.device("imu0")).path
    reader = _reader(open_imu(port, adapter), manual_clock)
    try:
        raw = _accel_counts(reader, manual_clock, w)
        assert 13000 < raw < 20000  # raw: about 16384 counts per g
        assert SIM_WRITER is not None
        done = write_unit(SIM_WRITER, SourcePort(lambda: reader.source, port, 0), "SN-1", parameters_of(w.truth[0]),
                          contextlib.nullcontext)
        first = int(done.rsplit(" ", 1)[1])
        assert done.startswith("linecal simulated register, first calibrated sample")
        assert first == w.imus[0].next_seq_at(w.physics.present_s())
        assert w.imus[0].register is not None
        assert _accel_counts(reader, manual_clock, w) == pytest.approx(ACCEL_COUNTS, abs=50)  # 9.81 +- 0.05 m/s^2
        assert reader.source.stats.garbage == 0
    finally:
        reader.stop()


class FlippingPort:
    """A UnitPort straight onto a fake unit whose line flips one bit of every command."""

    def __init__(self, unit: FakeImu, flip_at: int | None) -> None:
        self.unit = unit
        self.flip_at = flip_at
        self.port = "fake://unit"

    def send(self, data: bytes) -> None:
        out = bytearray(data)
        if self.flip_at is not None:
            out[self.flip_at] ^= 0x04
        self.unit.write(bytes(out))

    def reply(self, prefix: bytes, timeout_s: float) -> bytes | None:
        for line in self.unit.read_available().split(b"\n"):
            if line.startswith(prefix):
                return line
        return None


def test_the_entry_point_reports_the_units_refusal_and_silence() -> None:
    _, _, _, unit = _twins()
    p = skewed_parameters()
    assert "first calibrated sample" in write_calibration(FlippingPort(unit, None), "SN-2", p, 1.0)
    _, _, _, unit = _twins()
    with pytest.raises(LinecalError, match=r"unit SN-2 on fake://unit refused the calibration write \(bad-checksum\)"):
        write_calibration(FlippingPort(unit, 30), "SN-2", p, 1.0)
    assert unit.register is None

    class Silent(FlippingPort):
        def reply(self, prefix: bytes, timeout_s: float) -> bytes | None:
            return None

    with pytest.raises(LinecalError, match=r"did not answer the calibration write within 0\.25 s"):
        write_calibration(Silent(unit, None), "SN-2", p, 0.25)


def test_source_port_waits_for_its_reply_and_drops_others(
        sim_world: Callable[[LineFormat | FrameFormat], SimWorld], manual_clock: ManualClock) -> None:
    w = sim_world(LineFormat())
    port = f"linecalsim://{w.name}/imu0"
    reader = _reader(open_imu(port, LineFormat()), manual_clock)
    try:
        sp = SourcePort(lambda: reader.source, port, 0)
        sp.send(cr.encode_raw())
        assert sp.reply(b"$NOTHING", 0.2) is None  # the unit's OK is not what was asked for: dropped
        sp.send(b"$CAL,ZAP*00\r\n")  # a checksum that does not match: refused
        reply = sp.reply(b"$CAL,", 5.0)
        assert reply is not None and cr.parse_reply(reply) == cr.Err("bad-checksum")
    finally:
        reader.stop()

    class Scripted:
        """A command port holding a reply to an earlier command, answering each send with the next line."""

        def __init__(self) -> None:
            self.waiting = [b"$CAL,OK,1*00"]
            self.answers = [b"$CAL,ERR,field-count*00"]

        def send(self, data: bytes) -> None:
            self.waiting.append(self.answers.pop(0))

        def take_replies(self) -> list[bytes]:
            out, self.waiting = self.waiting, []
            return out

    scripted = Scripted()
    sp = SourcePort(lambda: scripted, "fake://", 2)
    sp.send(b"$CAL,W*00\r\n")
    assert sp.reply(b"$CAL,", 1.0) == b"$CAL,ERR,field-count*00"  # not the stale OK of an earlier command
    with pytest.raises(LinecalError, match=r"the IMU adapter of slot 3 .*cannot send commands"):
        SourcePort(lambda: object(), "/dev/ttyX", 3).send(b"$CAL,RAW*26\r\n")


WRITER_PROGRAM = textwrap.dedent('''
    """A stand-alone writer: the $CAL,W sentence from the parameters file, onto the port, and its reply."""
    import json, os, select, sys, time, tty

    port, parameters, serial = sys.argv[1:4]
    p = json.load(open(parameters))
    values = []
    for kind in ("accel", "mag", "gyro"):
        values += [v for row in p[kind]["gain"] for v in row] + p[kind]["bias"]
    body = ("CAL,W," + ",".join(repr(float(v)) for v in values)).encode()
    check = 0
    for c in body:
        check ^= c
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    os.write(fd, b"$" + body + b"*%02X\\r\\n" % check)
    seen, deadline = b"", time.monotonic() + 5.0
    while b"$CAL," not in seen or b"\\n" not in seen[seen.index(b"$CAL,"):]:
        if time.monotonic() > deadline:
            sys.exit("no reply from " + port)
        if select.select([fd], [], [], 0.05)[0]:
            seen += os.read(fd, 4096)
    reply = seen[seen.index(b"$CAL,"):].split(b"\\n")[0].decode()
    print(serial, reply)
    sys.exit(0 if reply.startswith("$CAL,OK,") else 4)
''')


def _command_writer(tmp_path: Path, program: str, timeout_s: float = 10.0) -> Writer:
    script = tmp_path / "writer.py"
    script.write_text(program)
    return Writer(command=[sys.executable, str(script), "{port}", "{parameters}", "{serial}"],
                  output_lsb=OutputLsb(**cr.OUTPUT_LSB), timeout_s=timeout_s)


def test_a_writer_command_opens_the_port_the_station_released(
        tmp_path: Path, sim_world: Callable[[LineFormat | FrameFormat], SimWorld], manual_clock: ManualClock,
        served: Callable[[SimDevice], PtyServer]) -> None:
    w = sim_world(LineFormat())
    pty = served(w.device("imu0"))
    slot: dict[str, ImuSource] = {"imu": open_imu(pty.path, LineFormat())}
    released: list[str] = []

    @contextlib.contextmanager
    def release() -> Iterator[None]:
        # what the agent does: close the slot's port for the command, open it again after
        slot["imu"].close()
        released.append("closed")
        yield
        slot["imu"] = open_imu(pty.path, LineFormat())
        released.append("reopened")

    closed_imu = slot["imu"]
    writer = _command_writer(tmp_path, WRITER_PROGRAM)
    done = write_unit(writer, SourcePort(lambda: slot["imu"], pty.path, 0), "SN-3", parameters_of(w.truth[0]),
                      release)
    assert done == f"command {sys.executable} exited 0"
    assert released == ["closed", "reopened"] and slot["imu"] is not closed_imu
    assert w.imus[0].register is not None
    assert w.imus[0].register.values == tuple(cr.flatten(parameters_of(w.truth[0])))  # every digit arrived
    reader = _reader(slot["imu"], manual_clock)
    try:
        assert _accel_counts(reader, manual_clock, w) == pytest.approx(ACCEL_COUNTS, abs=50)
    finally:
        reader.stop()


def test_a_failing_or_hanging_writer_command_is_an_error_quoting_it(tmp_path: Path) -> None:
    p = UnitParameters.model_validate(skewed_parameters().model_dump())
    port = SourcePort(lambda: object(), "/dev/ttyNONE", 0)
    failing = _command_writer(tmp_path, "import sys\nfor i in range(8):\n    print('step', i, file=sys.stderr)\n"
                                        "print('unit not found on', sys.argv[1], file=sys.stderr)\nsys.exit(3)\n")
    with pytest.raises(LinecalError, match=r"writing unit SN-4's calibration failed: .* exited 3; its stderr: "
                                           r"step 4 \| step 5 \| step 6 \| step 7 \| unit not found on /dev/ttyNONE$"):
        write_unit(failing, port, "SN-4", p, contextlib.nullcontext)
    hanging = _command_writer(tmp_path, "import threading\nthreading.Event().wait()\n", timeout_s=0.5)
    with pytest.raises(LinecalError, match=r"did not finish within 0\.5 s"):
        write_unit(hanging, port, "SN-4", p, contextlib.nullcontext)
    missing = Writer(command=[str(tmp_path / "no-such-writer"), "{port}"], output_lsb=OutputLsb(**cr.OUTPUT_LSB))
    with pytest.raises(ConfigError, match="no-such-writer cannot be run"):
        write_unit(missing, port, "SN-4", p, contextlib.nullcontext)


def test_entry_points_that_are_not_there_or_fail(tmp_path: Path) -> None:
    lsb = OutputLsb(**cr.OUTPUT_LSB)
    port = SourcePort(lambda: object(), "/dev/ttyNONE", 0)
    p = skewed_parameters()
    with pytest.raises(ConfigError, match=r"module 'no_such_vendor\.flash' cannot be imported"):
        write_unit(Writer(entry_point="no_such_vendor.flash:write", output_lsb=lsb), port, "SN-5", p,
                   contextlib.nullcontext)
    with pytest.raises(ConfigError, match="has no function 'write_everything'"):
        write_unit(Writer(entry_point="stations.sim.unit_writer:write_everything", output_lsb=lsb), port, "SN-5", p,
                   contextlib.nullcontext)
    # the simulated writer on an adapter that cannot send: the entry point's failure, naming the unit
    with pytest.raises(LinecalError, match="writing unit SN-5's calibration failed: the IMU adapter of slot 0"):
        write_unit(Writer(entry_point="stations.sim.unit_writer:write_calibration", output_lsb=lsb), port, "SN-5", p,
                   contextlib.nullcontext)
