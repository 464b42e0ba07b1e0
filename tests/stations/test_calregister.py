"""The simulated unit's calibration register: byte vectors of its protocol, and what a write does to the
samples of the fake IMU (raw before, calibrated by eq. 1 after, raw again on ``$CAL,RAW``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import DataError
from shared.product import builtin_product
from shared.wire.messages import Pose
from shared.wire.results import SensorParameters, UnitParameters
from stations.clock import VirtualClock
from stations.imu.framed import FrameStream
from stations.imu.line import LineDecoder, LineFormat
from stations.sim import calregister as cr
from stations.sim.faults import CalWriteCorrupt, fault_named, fault_slot
from stations.sim.imu_fake import FakeImu
from stations.sim.truth import Environment, SensorTruth, UnitTruth
from stations.sim.world import SimWorld
from tests.stations.test_sim_physics import world


def parameters_of(truth: UnitTruth) -> UnitParameters:
    """The unit's true eq. 1 parameters, as the solver would send them."""
    def sensor(s: SensorTruth, unit: str) -> SensorParameters:
        return SensorParameters(gain=s.gain, bias=s.bias, output_unit=unit)
    return UnitParameters(accel=sensor(truth.accel, "m/s^2"), mag=sensor(truth.mag, "field"),
                          gyro=sensor(truth.gyro, "deg/s"))


def skewed_parameters() -> UnitParameters:
    """Non-symmetric gains and biases of both signs: a transposed K or a flipped b changes every output."""
    def sensor(g: float, b: list[float]) -> SensorParameters:
        K = [[g, 0.05 * g, -0.02 * g], [-0.03 * g, 1.02 * g, 0.04 * g], [0.01 * g, -0.06 * g, 0.98 * g]]
        return SensorParameters(gain=K, bias=b, output_unit="x")
    return UnitParameters(accel=sensor(9.81 / 16384, [0.3, -0.2, 0.15]), mag=sensor(1 / 534, [0.4, -0.3, 0.2]),
                          gyro=sensor(1 / 65.5, [1.5, -2.0, 0.7]))


# -- the byte protocol -----------------------------------------------------------------------------------
def test_checksum_and_sentence_vectors() -> None:
    assert cr.checksum(b"CAL,RAW") == 0x26  # 43^41^4C^2C^52^41^57, by hand
    assert cr.encode_raw() == b"$CAL,RAW*26\r\n"
    assert cr.encode_ok(12345) == b"$CAL,OK,12345*" + f"{cr.checksum(b'CAL,OK,12345'):02X}".encode() + b"\n"
    assert cr.parse_reply(cr.encode_ok(12345)) == cr.Ok(12345)
    assert cr.parse_reply(cr.encode_err("bad-checksum").rstrip(b"\n")) == cr.Err("bad-checksum")
    with pytest.raises(DataError, match="neither"):
        cr.parse_reply(cr.sentence("CAL,MAYBE", b"\n"))


def test_a_write_carries_36_repr_floats_in_order_accel_mag_gyro() -> None:
    p = skewed_parameters()
    line = cr.encode_write(p)
    assert line.startswith(b"$CAL,W,") and line.endswith(b"\r\n")
    fields = cr.split_sentence(line)
    assert len(fields) == 2 + 36
    values = [float(x) for x in fields[2:]]
    assert values[0:9] == [v for row in p.accel.gain for v in row] and values[9:12] == p.accel.bias
    assert values[12:21] == [v for row in p.mag.gain for v in row] and values[21:24] == p.mag.bias
    assert values[24:33] == [v for row in p.gyro.gain for v in row] and values[33:36] == p.gyro.bias
    command = cr.parse_command(line)
    assert isinstance(command, cr.WriteCommand)
    assert command.register.gain("accel")[0][1] == p.accel.gain[0][1]  # row-major, every digit
    assert command.register.gain("mag")[2] == tuple(p.mag.gain[2])
    assert command.register.bias("gyro") == tuple(p.gyro.bias)
    assert isinstance(cr.parse_command(cr.encode_raw()), cr.RawCommand)


def _flip(data: bytes, byte: int, bit: int) -> bytes:
    out = bytearray(data)
    out[byte] ^= 1 << bit
    return bytes(out)


@pytest.mark.parametrize(("line", "reason"), [
    (_flip(cr.encode_write(skewed_parameters()), 20, 0), "bad-checksum"),  # a bit flipped in transit
    (_flip(cr.encode_raw(), 10, 2), "bad-checksum"),  # in the checksum itself
    (cr.sentence("CAL,W," + ",".join(["1.0"] * 35)), "field-count"),
    (cr.sentence("CAL,W," + ",".join(["1.0"] * 37)), "field-count"),
    (cr.sentence("CAL,W," + ",".join(["1.0"] * 35 + ["nan"])), "non-finite"),
    (cr.sentence("CAL,W," + ",".join(["inf"] + ["1.0"] * 35)), "non-finite"),
    (cr.sentence("CAL,W," + ",".join(["1.0"] * 35 + ["1x"])), "not-a-number"),
    (cr.sentence("CAL,Z"), "unknown-command"),
    (b"CAL,RAW*26\r\n", "framing"),
    (b"$CAL,RAW\r\n", "framing"),
])
def test_malformed_commands_are_refused_with_the_reason(line: bytes, reason: str) -> None:
    with pytest.raises(cr.CalProtocolError) as err:
        cr.parse_command(line)
    assert err.value.reason == reason


def test_encoding_refuses_what_the_register_cannot_hold() -> None:
    with pytest.raises(DataError, match="36 numbers"):
        cr.encode_write_values([1.0] * 35)
    with pytest.raises(DataError, match="finite"):
        cr.encode_write_values([1.0] * 35 + [math.nan])
    bad = skewed_parameters().model_copy(update={"mag": SensorParameters(gain=[[1.0, 0.0]], bias=[0.0, 0.0, 0.0],
                                                                          output_unit="x")})
    with pytest.raises(DataError, match="mag parameters"):
        cr.encode_write(bad)


def test_the_flash_error_flips_one_bit_of_the_float32_image() -> None:
    assert cr.flip_float32_bit(1.0, 22) == 1.5  # the mantissa's top bit: a gain off by half of 1.0
    assert cr.flip_float32_bit(1.5, 22) == 1.0
    assert cr.flip_float32_bit(2.0, 31) == -2.0
    assert cr.flip_float32_bit(1.0, 0) == pytest.approx(1.0 + 2.0**-23, rel=1e-12)


def test_the_simulated_products_writer_matches_the_units_output_scale() -> None:
    writer = builtin_product("sim-imu").writer
    assert writer is not None
    assert writer.entry_point == "stations.sim.unit_writer:write_calibration"
    assert writer.output_lsb.model_dump() == cr.OUTPUT_LSB == {"accel": 1e-3, "mag": 1e-4, "gyro": 1 / 64}


# -- the fake IMU's register --------------------------------------------------------------------------
def _twins(output: str = "line", corrupt: tuple[int, int] | None = None) -> tuple[SimWorld, VirtualClock, FakeImu,
                                                                                  FakeImu]:
    """Two fake units with the same truth and noise on one still gimbal: one stays raw, one gets written."""
    w, g, clock = world(seed=3, pot_nonlinearity_deg=0.0)
    g.move(Pose(roll_deg=30, tilt_deg=60))  # gravity and the field on every axis
    clock.sleep(1.0)
    make = {"physics": w.physics, "truth": w.truth[0], "env": Environment(), "seed": 11, "rate_hz": 256.0,
            "start_s": w.physics.present_s()}
    raw = FakeImu(**make, output=output)  # type: ignore[arg-type]
    written = FakeImu(**make, output=output, corrupt_write=corrupt)  # type: ignore[arg-type]
    return w, clock, raw, written


def _expected(p: UnitParameters, u: np.ndarray, lo: int = -(2**31), hi: int = 2**31 - 1) -> np.ndarray:
    out = np.empty_like(u)
    for col, kind in ((0, "accel"), (3, "gyro"), (6, "mag")):
        s: SensorParameters = getattr(p, kind)
        c = u[:, col:col + 3].astype(float) @ np.asarray(s.gain).T - np.asarray(s.bias)
        out[:, col:col + 3] = np.clip(np.rint(c / cr.OUTPUT_LSB[kind]), lo, hi)
    return out


def test_after_a_write_every_sample_from_the_acknowledged_one_is_k_u_minus_b_in_output_counts() -> None:
    w, clock, raw, written = _twins()
    clock.sleep(0.5)
    p = skewed_parameters()
    first = written.next_seq_at(w.physics.present_s())
    written.write(cr.encode_write(p)[:30])  # a command split over two writes
    written.write(cr.encode_write(p)[30:])
    clock.sleep(0.5)
    s_raw, u = raw.read_samples()
    s_cal, c = written.read_samples()
    np.testing.assert_array_equal(s_raw, s_cal)
    assert written.read_available() == cr.encode_ok(first)
    before = s_cal < first
    assert before.sum() > 100 and (~before).sum() > 100
    np.testing.assert_array_equal(c[before], u[before])  # made before the write: raw
    # fails if the lsb were 2x, b's sign flipped or K transposed (K is not symmetric)
    np.testing.assert_array_equal(c[~before], _expected(p, u[~before]))
    wrong_K = p.model_copy(update={"accel": SensorParameters(gain=np.asarray(p.accel.gain).T.tolist(),
                                                             bias=p.accel.bias, output_unit="x")})
    assert np.abs(c[~before] - _expected(wrong_K, u[~before]))[:, :3].max() > 50
    # RAW: raw again from the acknowledged sample on; the reply line comes before the samples
    first = written.next_seq_at(w.physics.present_s())
    written.write(cr.encode_raw())
    clock.sleep(0.3)
    stream = written.read_available()
    assert stream.startswith(cr.encode_ok(first))
    decoder = LineDecoder(LineFormat())
    block = decoder.feed(stream)
    assert decoder.replies.take() == [cr.encode_ok(first).rstrip(b"\n")] and decoder.stats.garbage == 0
    s_raw, u = raw.read_samples()
    assert block.seq[0] == first
    np.testing.assert_array_equal(block.seq, s_raw)
    np.testing.assert_array_equal(block.data, u)


def test_the_true_parameters_written_give_the_true_field_and_frames_clip_to_int16() -> None:
    for output in ("line", "framed"):
        w, clock, _, unit = _twins(output)
        unit.write(cr.encode_write(parameters_of(w.truth[0])))
        unit.read_available()
        clock.sleep(1.0)
        _, c = unit.read_samples()
        accel = np.linalg.norm(c[:, 0:3].mean(axis=0)) * cr.ACCEL_LSB_MPS2
        mag = np.linalg.norm(c[:, 6:9].mean(axis=0)) * cr.MAG_LSB
        gyro = np.abs(c[:, 3:6].mean(axis=0)).max() * cr.GYRO_LSB_DPS
        assert accel == pytest.approx(9.81, abs=0.05)
        assert mag == pytest.approx(1.0, abs=0.01)
        assert gyro < 0.5  # still; only the drift since the start remains
    # an output beyond int16 is clipped in frames, kept in lines
    huge = skewed_parameters().model_copy(update={"accel": SensorParameters(
        gain=(np.eye(3) * 9.81 / 16384 * 10).tolist(), bias=[0.0, 0.0, 0.0], output_unit="x")})
    for output, limit in (("framed", 2**15 - 1), ("line", 2**31 - 1)):
        w, clock, raw, unit = _twins(output)
        unit.write(cr.encode_write(huge))
        unit.read_available()
        raw.read_samples()
        clock.sleep(0.2)
        _, u = raw.read_samples()
        stream = unit.read_available()  # through the bytes: an int16 frame must be able to carry them
        c = (FrameStream() if output == "framed" else LineDecoder(LineFormat())).feed(stream).data
        np.testing.assert_array_equal(c, _expected(huge, u, -limit - 1, limit))
        assert (np.abs(c[:, :3]).max() >= limit) == (output == "framed")


def test_a_corrupted_command_is_refused_and_changes_nothing() -> None:
    _, clock, raw, unit = _twins()
    unit.write(b"noise\n" + _flip(cr.encode_write(skewed_parameters()), 40, 1))
    reply = unit.read_available().partition(b"\n")[0]
    raw.read_samples()
    assert cr.parse_reply(reply) == cr.Err("bad-checksum")
    assert unit.register is None
    clock.sleep(0.2)
    np.testing.assert_array_equal(unit.read_samples()[1], raw.read_samples()[1])


def test_reading_in_any_chunks_gives_the_same_calibrated_samples() -> None:
    runs = []
    for chunk_s in (0.013, 0.4):
        _, clock, _, unit = _twins()
        p = skewed_parameters()
        parts = []
        for t_write, command in ((0.3, cr.encode_write(p)), (0.9, cr.encode_raw()), (1.1, cr.encode_write(p))):
            while clock.now() < t_write + 1.0 - 1e-9:
                clock.sleep(min(chunk_s, t_write + 1.0 - clock.now()))
                parts.append(unit.read_samples()[1])
            unit.write(command)
        clock.sleep(0.5)
        parts.append(unit.read_samples()[1])
        runs.append(np.vstack(parts))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_cal_write_corrupt_stores_a_gain_a_third_off_and_still_acknowledges() -> None:
    assert fault_slot(fault_named("cal-write-corrupt", 1)) == 1
    w, g, clock = world(seed=3, pot_nonlinearity_deg=0.0, faults=[CalWriteCorrupt(slot=0)])
    assert w.imus[0].corrupt_write == (0, 22) and w.imus[1].corrupt_write is None
    g.move(Pose(tilt_deg=80))  # gravity mostly along the sensor's x
    clock.sleep(1.0)
    out = []
    for slot in (0, 1):
        unit = w.imus[slot]
        unit.write(cr.encode_write(parameters_of(w.truth[slot])))
        assert isinstance(cr.parse_reply(unit.read_available().partition(b"\n")[0]), cr.Ok)
    clock.sleep(1.0)
    for slot in (0, 1):
        out.append(w.imus[slot].read_samples()[1][-200:, 0:3].mean(axis=0) * cr.ACCEL_LSB_MPS2)
    bad, good = out
    assert np.linalg.norm(good) == pytest.approx(9.81, abs=0.05)
    assert abs(bad[0] / good[0] - 1) > 0.10  # the flash error shows only in the calibrated output
    np.testing.assert_allclose(bad[1:], good[1:], atol=0.05)
    stored, sent = w.imus[0].register, cr.flatten(parameters_of(w.truth[0]))
    assert stored is not None and stored.values[1:] == tuple(sent[1:])
    # a new batch of units starts raw with an empty register, its fault armed again
    w.new_units(run=1)
    assert w.imus[0].register is None and w.imus[0].corrupt_write == (0, 22)


def test_a_command_line_may_be_long_but_one_that_never_ends_is_dropped() -> None:
    _, _, _, unit = _twins()
    padded = cr.sentence("CAL,W," + ",".join(["1." + "0" * 85] * 36))  # 3.2 kB: every number 1
    assert 3000 < len(padded) < 4096
    unit.write(padded[:3000])  # in two parts: the unit holds 3 kB of a line waiting for its end
    unit.write(padded[3000:])
    assert unit.read_available().startswith(b"$CAL,OK,") and unit.register == cr.Register((1.0,) * 36)
    unit.write(b"$CAL,W," + b"1.0," * 1100)  # 4.4 kB and no end: the unit gives up on it
    assert unit.read_available().startswith(cr.encode_err("framing"))
    unit.write(b"*00\r\n" + cr.encode_raw())  # the tail of the dropped line is no command; the next one is
    first = unit.next_seq_at(unit.physics.present_s())
    assert cr.parse_reply(unit.read_available().partition(b"\n")[0]) == cr.Ok(first)
