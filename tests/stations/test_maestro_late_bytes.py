"""The driver's resynchronisation, byte by byte: a scripted serial port whose far end answers each asking
when the test says, and the real driver reading it. Every asking answers its own value, so a test sees
which answer the driver took: a late one must never pass for the answer to a later asking or question."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from shared.errors import ConfigError, DeviceError
from stations.maestro import driver as driver_module
from stations.maestro import protocol as p
from stations.maestro.driver import MaestroDriver
from stations.sim.maestro_fake import MaestroParser


@dataclass(frozen=True)
class After:
    """The answer reaches the driver this long after its asking (or later: answers keep their order)."""

    seconds: float


@dataclass(frozen=True)
class With:
    """The answer reaches the driver as asking ``index`` is sent, just in front of that asking's answer."""

    index: int


#: When an answer arrives; ``None``: never (lost).
Due = After | With | None


def value(channel: int, asking: int) -> int:
    """What asking number ``asking`` of Get Position ``channel`` answers (quarter-us, inside 14 bits)."""
    return 4000 + 100 * channel + asking


class ScriptedPort:
    """The serial port as the driver uses it. Asking ``i`` (every query sent, counted from 0) is answered at
    ``due[i]`` (default at once) with ``value(channel, i)`` for Get Position, followed by ``extra[i]``; with
    ``rest[i]`` only its first byte comes then, the others at ``rest[i]``."""

    def __init__(self, timeout_s: float, due: dict[int, Due], extra: dict[int, bytes], rest: dict[int, Due]) -> None:
        self.timeout_s = timeout_s
        self.due = due
        self.extra = extra
        self.rest = rest
        self.askings: list[tuple[int, bytes]] = []  # (command, data bytes) in the order sent
        self._parser = MaestroParser()
        self._pending: list[tuple[After | With, float, bytes]] = []  # not arrived yet: (due, asked at, bytes)
        self._rx = bytearray()

    def _arrive(self) -> None:
        # in order, as a Maestro answers: an answer due now waits behind an earlier one still late
        now = time.monotonic()
        while self._pending:
            due, asked_at, data = self._pending[0]
            ready = (now >= asked_at + due.seconds) if isinstance(due, After) else len(self.askings) > due.index
            if not ready:
                return
            self._rx += data
            del self._pending[0]

    def write(self, data: bytes) -> int:
        for cmd, args, _ in self._parser.feed(data):
            if cmd not in p.REPLY_BYTES:
                continue
            i = len(self.askings)
            self.askings.append((cmd, args))
            answer = value(args[0], i) if cmd == p.GET_POSITION else 0
            reply = answer.to_bytes(p.REPLY_BYTES[cmd], "little") + self.extra.get(i, b"")
            parts = [(self.due.get(i, After(0.0)), reply)]
            if i in self.rest:
                parts = [(parts[0][0], reply[:1]), (self.rest[i], reply[1:])]
            for due, data in parts:
                if due is not None:
                    self._pending.append((due, time.monotonic(), data))
            self._arrive()
        return len(data)

    def read(self, size: int) -> bytes:
        deadline = time.monotonic() + self.timeout_s
        self._arrive()
        while len(self._rx) < size and time.monotonic() < deadline:
            time.sleep(0.001)  # a serial read blocks until its bytes came or its timeout passed
            self._arrive()
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    @property
    def in_waiting(self) -> int:
        self._arrive()
        return len(self._rx)

    def reset_input_buffer(self) -> None:
        self._arrive()
        self._rx.clear()

    def close(self) -> None:
        pass

    def positions_asked(self) -> list[int]:
        """The channel of every Get Position sent, in order."""
        return [args[0] for cmd, args in self.askings if cmd == p.GET_POSITION]


Scripted = Callable[..., tuple[MaestroDriver, ScriptedPort]]


@pytest.fixture
def scripted(monkeypatch: pytest.MonkeyPatch) -> Iterator[Scripted]:
    """``scripted(due=..., extra=..., rest=..., timeout_s=..., retries=...)``: the real driver on a scripted
    port (see ``ScriptedPort``)."""
    drivers: list[MaestroDriver] = []

    def make(due: dict[int, Due] | None = None, extra: dict[int, bytes] | None = None,
             rest: dict[int, Due] | None = None, timeout_s: float = 0.05,
             retries: int = 4) -> tuple[MaestroDriver, ScriptedPort]:
        port = ScriptedPort(timeout_s, due or {}, extra or {}, rest or {})
        monkeypatch.setattr(driver_module, "open_port", lambda url, **kwargs: port)
        drivers.append(MaestroDriver("scripted", timeout_s=timeout_s, quiet_s=0.01, retries=retries))
        return drivers[-1], port

    yield make
    for d in drivers:
        d.close()


def test_a_late_answer_arriving_with_the_next_askings_answer_is_discarded(scripted: Scripted) -> None:
    driver, port = scripted(due={0: With(1)})
    # bytes on the line: nothing within the timeout; asked again: 4100 (late), 4101 (asking 1's answer)
    assert driver.get_position(1) == value(1, 1)
    assert driver.late_answers == 1 and driver.stale_bytes == 2
    assert driver.get_position(0) == value(0, 2)  # the next question reads its own answer, nothing shifted
    assert port.positions_asked() == [1, 1, 0]


def test_a_late_answer_arriving_while_the_next_asking_is_outstanding_is_not_its_answer(scripted: Scripted) -> None:
    # asking 0's answer comes while asking 1 waits, and asking 1's only while asking 2 waits: the first two
    # bytes asking 1 gets are asking 0's (a driver taking them would report 4100 for asking 1)
    driver, port = scripted(due={0: With(1), 1: With(2)})
    assert driver.get_position(1) == value(1, 2)
    assert driver.late_answers == 2 and driver.stale_bytes == 4
    assert driver.get_position(2) == value(2, 3)
    assert port.positions_asked() == [1, 1, 1, 2]


def test_a_late_answer_in_a_burst_behind_the_next_questions_is_not_taken_for_it(scripted: Scripted) -> None:
    # Get Position 1 gets nothing, however often asked (the Maestro looks silent and is given up); then all
    # five late answers come in one burst, in front of the answer to the next question's first asking
    driver, port = scripted(due=dict.fromkeys(range(5), With(5)))
    with pytest.raises(DeviceError, match="no Maestro answers on this port"):
        driver.get_position(1)
    # the burst (4100..4104) and asking 5's answer: the driver hears bytes behind the first pair, discards
    # them all, waits for quiet and asks again
    assert driver.get_position(0) == value(0, 6)
    assert driver.stale_bytes == 12
    assert port.positions_asked() == [1] * 5 + [0, 0]


def test_after_giving_up_on_a_late_maestro_the_next_question_waits_for_its_last_answers(scripted: Scripted) -> None:
    # asking 0 answers with asking 1, asking 1 well after its own timeout: given up ("late"), and the answer
    # still owed arrives while the next question would be waiting, had it been asked
    driver, port = scripted(due={0: With(1), 1: After(0.15)}, timeout_s=0.1, retries=1)
    with pytest.raises(DeviceError, match=r"asked 2 times: the Maestro answered late 1 time\(s\)") as caught:
        driver.get_position(1)
    assert "raise timeout_s in the station file's [maestro]" in str(caught.value)
    assert driver.get_position(0) == value(0, 2)
    assert driver.stale_bytes == 4  # both late answers
    assert port.positions_asked() == [1, 1, 0]


def test_a_maestro_answering_every_asking_late_is_reported_late_not_absent(scripted: Scripted) -> None:
    driver, port = scripted(due={i: With(i + 1) for i in range(5)})
    with pytest.raises(DeviceError) as caught:
        driver.get_position(3)
    text = str(caught.value)
    assert "gave no Get Position answer within 0.05 s of the question, asked 5 times" in text, text
    assert "the Maestro answered late 4 time(s)" in text and "no Maestro answers" not in text
    assert len(port.askings) == 5


def test_a_maestro_that_never_answers_is_asked_a_bounded_number_of_times_and_reported_absent(
        scripted: Scripted) -> None:
    driver, port = scripted(due=dict.fromkeys(range(10)), retries=2)
    with pytest.raises(DeviceError) as caught:
        driver.get_moving_state()
    text = str(caught.value)
    assert text.startswith("Maestro on scripted gave 0 of 1 reply bytes to Get Moving State within 0.05 s, asked "
                           "3 times: no Maestro answers on this port."), text
    assert len(port.askings) == 3
    with pytest.raises(DeviceError, match="asked 3 times: no Maestro answers"):
        driver.get_position(0)  # the next question is not held up by answers a silent Maestro never gave
    assert len(port.askings) == 6


def test_bytes_behind_an_answer_make_it_doubtful_and_it_is_asked_again(scripted: Scripted) -> None:
    driver, port = scripted(extra={0: b"\x07"})
    assert driver.get_position(4) == value(4, 1)
    assert driver.stale_bytes == 3
    assert driver.get_position(4) == value(4, 2)
    assert port.positions_asked() == [4, 4, 4]


def test_an_answer_cut_short_is_counted_out_and_the_next_asking_answers(scripted: Scripted) -> None:
    # only the first byte of asking 0's answer comes in time, its second with asking 1's answer: the driver
    # discards that one byte and takes asking 1's two (a driver taking the first two would read 0x65 | 0x11 << 8)
    driver, port = scripted(rest={0: With(1)})
    assert driver.get_position(5) == value(5, 1)
    assert driver.late_answers == 1 and driver.stale_bytes == 2
    assert driver.get_errors() == []  # and the line is in step for the next question
    assert port.positions_asked() == [5, 5]


def test_retries_must_not_be_negative(scripted: Scripted) -> None:
    with pytest.raises(ConfigError, match="retries -1 is negative"):
        scripted(retries=-1)
