"""The hand-off of filed records to the plant's MES against a real HTTP receiver on loopback: down for a while
(connections refused, then 503), then back: it gets every record, each accepted once; a record it refuses for
good goes to the dead-letter folder with the reason; records waiting when the pusher stops are pushed by the
next one; the results service files while the MES is down, and pushes a record sent again under the same id."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from services.results.mes_config import MesConfig
from services.results.mes_outbox import record_id
from services.results.mes_push import MesPusher
from shared.errors import ConfigError
from shared.fileconfig import load_toml
from shared.records import CalibrationRecord
from tests.conftest import free_port
from tests.services.results.mes_receiver import MesReceiver
from tests.services.results.units import store_request


def _records(*serials: str) -> list[CalibrationRecord]:
    return [store_request(s, run_id="g1-run-7").record for s in serials]


def _poll(check: Callable[[], bool], timeout_s: float = 60.0) -> bool:
    """Wait for ``check`` on the pusher's own counters (its thread counts them), polling until the deadline."""
    deadline = time.monotonic() + timeout_s
    pace = threading.Event()  # never set: the poll's pace
    while not check():
        if time.monotonic() > deadline:
            return False
        pace.wait(0.02)
    return True


@pytest.fixture
def receiver() -> Iterator[MesReceiver]:
    r = MesReceiver(free_port(), unavailable=2, refuse=frozenset({"SN-BAD"}))
    yield r
    r.stop()


@pytest.fixture
def make_pusher(tmp_path: Path, receiver: MesReceiver) -> Iterator[Callable[[], MesPusher]]:
    made: list[MesPusher] = []
    config = MesConfig(url=receiver.url, timeout_s=5.0, retry_first_s=0.02, retry_max_s=0.2)

    def make() -> MesPusher:
        pusher = MesPusher(config, tmp_path / "results")
        made.append(pusher)
        return pusher

    yield make
    for p in made:
        p.close()


def test_every_record_reaches_a_receiver_that_was_down(make_pusher: Callable[[], MesPusher],
                                                       receiver: MesReceiver, tmp_path: Path) -> None:
    pusher = make_pusher()
    records = _records("SN-1", "SN-BAD", "SN-2", "SN-3")
    for rec in records:
        pusher.submit(rec)
    # nothing listens yet: the pushes are refused and tried again, the records wait on disk
    assert _poll(lambda: pusher.counters["retried"] >= 3)
    assert pusher.waiting() == 4
    receiver.start()  # back, answering 503 twice before it takes records
    good = {record_id(r) for r in records if r.unit_serial != "SN-BAD"}
    assert receiver.wait(lambda r: set(r.accepted) == good)
    assert _poll(lambda: pusher.waiting() == 0)
    assert receiver.answers[503] == 2 and receiver.answers[422] == 1
    assert all(n == 1 for n in receiver.accepted.values()), receiver.accepted  # each accepted once
    assert not receiver.mismatched  # the header and the body name the same record
    assert receiver.records[record_id(records[0])]["unit_serial"] == "SN-1"
    # the pusher counts a record once it is out of the outbox: a moment after waiting() saw it gone
    assert _poll(lambda: pusher.counters["accepted"] == 3 and pusher.counters["dead_lettered"] == 1), pusher.counters
    dead = pusher.outbox.dead_letters()
    assert len(dead) == 1
    letter = json.loads(dead[0].read_text())
    assert letter["record_id"] == record_id(records[1]) and letter["http_status"] == 422
    assert "422" in letter["dead_letter_reason"] and "not in the work order" in letter["dead_letter_reason"]
    assert letter["record"]["unit_serial"] == "SN-BAD"
    # beside the results directory, not in it (the store's own checks see only units there)
    assert pusher.outbox.folder == tmp_path / "mes-outbox"


def test_a_restart_resumes_the_pushes(make_pusher: Callable[[], MesPusher], receiver: MesReceiver) -> None:
    first = make_pusher()
    records = _records("SN-4", "SN-5")
    for rec in records:
        first.submit(rec)
    assert _poll(lambda: first.counters["retried"] >= 1)
    first.close()
    assert first.waiting() == 2  # kept on disk for the next start
    receiver.unavailable = 0
    receiver.start()
    second = make_pusher()
    assert receiver.wait(lambda r: set(r.accepted) == {record_id(x) for x in records})
    assert _poll(lambda: second.waiting() == 0)
    assert all(n == 1 for n in receiver.accepted.values())
    assert not second.outbox.dead_letters()


def test_the_mes_table_is_checked(tmp_path: Path) -> None:
    from services.results.service import ResultsConfig

    path = tmp_path / "results.toml"
    path.write_text('[mes]\nurl = "ftp://mes/records"\n')
    with pytest.raises(ConfigError, match=r"mes\.url: expected an http:// or https:// URL"):
        load_toml(path, ResultsConfig)
    path.write_text('[mes]\nurl = "https://mes.plant.example/api"\nretry_first_s = 10\nretry_max_s = 1\n')
    with pytest.raises(ConfigError, match="retry_max_s"):
        load_toml(path, ResultsConfig)


def test_the_results_service_files_while_the_mes_is_down(client: Callable[[], zenoh.Session], tmp_path: Path,
                                                         receiver: MesReceiver) -> None:
    from services.results.service import ResultsConfig, ResultsService

    mes = MesConfig(url=receiver.url, timeout_s=5.0, retry_first_s=0.02, retry_max_s=0.2)
    service = ResultsService(client(), ResultsConfig(line="l", out=tmp_path / "out", plots=False, mes=mes))
    try:
        request = store_request("SN-9", run_id="g1-run-9")
        # filed and acknowledged at once, with nobody listening at the MES's address
        assert service.handle(request).status == "stored"
        assert service.mes is not None and _poll(lambda: service.mes.counters["retried"] >= 1)  # type: ignore[union-attr]
        # the solver sends it again (it had no acknowledgement): stored once, pushed again under the same id
        assert service.handle(request).status == "duplicate"
        receiver.start()
        rid = record_id(request.record)
        assert receiver.wait(lambda r: r.answers[200] == 2)
        assert set(receiver.records) == {rid} and receiver.accepted[rid] == 2  # the MES keeps it once
        assert _poll(lambda: service.mes.waiting() == 0)  # type: ignore[union-attr]
    finally:
        service.close()
