"""The plant's record database on PostgreSQL: the results services of two lines file into one database and the
look-ups find a unit tested on both; a database that goes away loses no record (it waits, sent again); one
that refuses the service stops it at start, naming the URL without its password; the schema's migrations run
once, however many writers start together."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import psycopg
import pytest
import zenoh

from linecal.cli import main
from services.results.postgres.schema import SCHEMA_VERSION
from services.results.reader import RecordIndex
from services.results.service import ResultsConfig, ResultsService
from services.results.store import ResultStore, StoreWriteError
from shared.errors import ConfigError, DataError, LinecalError
from shared.fileconfig import load_toml
from shared.records import Verdict
from shared.wire.results import StoreAck, StoreRequest
from tests.postgres import Cluster
from tests.services.results.tcp_relay import Relay
from tests.services.results.test_robustness import _payload, _store
from tests.services.results.units import store_request

#: (line, station, serial, run id, ended at, verdict): SN-7 failed on line A, then passed on line B.
RUNS = (("line-a", "ga1", "SN-7", "ga1-run-1", "2026-03-01T08:00:00+00:00", Verdict.FAIL),
        ("line-a", "ga1", "SN-8", "ga1-run-2", "2026-03-01T09:00:00+00:00", Verdict.PASS),
        ("line-b", "gb1", "SN-7", "gb1-run-1", "2026-03-02T10:00:00+00:00", Verdict.PASS))


def _request(line: str, station: str, serial: str, run_id: str, ended_at: str, verdict: Verdict) -> StoreRequest:
    req = store_request(serial, run_id=run_id)
    record = req.record.model_copy(update={"line": line, "station": station, "ended_at": ended_at, "verdict": verdict})
    return StoreRequest(record=record, files=req.files)


@pytest.fixture
def relay(postgres_cluster: Cluster) -> Iterator[Relay]:
    """The way to the session's PostgreSQL, which the test can cut."""
    r = Relay(postgres_cluster.port)
    yield r
    r.close()


def _through(url: str, cluster: Cluster, relay: Relay) -> str:
    return url.replace(f":{cluster.port}/", f":{relay.port}/")


def test_two_lines_file_into_one_database_and_look_ups_find_a_unit_tested_on_both(
        postgres_url: str, tmp_path: Path, client: Callable[[], zenoh.Session],
        capsys: pytest.CaptureFixture[str]) -> None:
    services = {line: ResultsService(client(), ResultsConfig(line=line, out=tmp_path / line, plots=False,
                                                             database=postgres_url))
                for line in ("line-a", "line-b")}
    try:
        for run in RUNS:
            assert services[run[0]].handle(_request(*run)).status == "stored"
    finally:
        for service in services.values():
            service.close()
    assert not (tmp_path / "line-a" / "index.sqlite").exists()  # the rows are in the database, the files on disk
    assert (tmp_path / "line-b" / "SN-7" / "gb1-run-1" / "calibration.json").is_file()

    assert main(["results", "history", "SN-7", "--database", postgres_url]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["ended", "line", "station", "verdict", "run", "failed", "checks"]
    assert [row.split()[1:5] for row in lines[1:3]] == [["line-a", "ga1", "FAIL", "ga1-run-1"],
                                                         ["line-b", "gb1", "PASS", "gb1-run-1"]]
    assert lines[3].startswith("2 run(s) of unit SN-7 in the record database postgresql://linecal@127.0.0.1:")

    results_toml = tmp_path / "results-b.toml"  # a line's own file names the database for the look-ups
    results_toml.write_text(f'line = "line-b"\nout = "line-b"\ndatabase = "{postgres_url}"\n')
    assert main(["results", "history", "SN-7", "--config", str(results_toml), "--line", "line-a"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and "ga1-run-1" in lines[1] and lines[2].startswith("1 run(s) of unit SN-7")

    assert main(["results", "list", "--database", postgres_url]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("3 calibration(s) in the record database")
    assert str(tmp_path / "line-b" / "SN-7" / "gb1-run-1") in lines[3]  # each unit's folder, on its line's disk
    assert main(["results", "list", "--database", postgres_url, "--line", "line-a", "--serial", "SN-8"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("1 calibration(s) in the record database")

    assert main(["results", "show", "SN-7", "--database", postgres_url, "--json"]) == 0
    assert '"run_id": "gb1-run-1"' in capsys.readouterr().out  # the latest, of line B
    assert main(["results", "show", "SN-7", "--database", postgres_url, "--line", "line-a", "--json"]) == 0
    assert '"run_id": "ga1-run-1"' in capsys.readouterr().out

    with RecordIndex(None, postgres_url) as index:  # the console's retest check sees every line
        assert index.passed(["SN-7", "SN-8", "SN-9"]) == {"SN-7", "SN-8"}
    for line, count in (("line-a", 2), ("line-b", 1)):  # each line's rows are a chain of their own
        assert main(["results", "verify", "--out", str(tmp_path / line), "--database", postgres_url, "--line", line,
                     "--allow-unsigned"]) == 0
        assert capsys.readouterr().out.startswith(f"all {count} record(s) in {tmp_path / line} are as filed")


def test_a_database_that_goes_away_loses_no_record(
        postgres_cluster: Cluster, postgres_url: str, relay: Relay, tmp_path: Path,
        client: Callable[[], zenoh.Session]) -> None:
    out = tmp_path / "out"
    url = _through(postgres_url, postgres_cluster, relay)
    service = ResultsService(client(), ResultsConfig(line="l", out=out, plots=False, database=url))
    asker = client()
    try:
        first = _store(asker, _payload("U1"))
        assert isinstance(first, StoreAck) and first.status == "stored"
        relay.cut()
        down = _store(asker, _payload("U2"))
        assert isinstance(down, str) and "cannot reach the record database postgresql://linecal@127.0.0.1" in down
        assert "what waits to be filed is sent again" in down
        assert not service.failed.is_set()  # the database may come back: the service goes on
        assert any("its index cannot take records" in p for p in service._not_ready())
        assert (out / "U2" / "run-1" / "calibration.json").is_file()  # the folder is whole, not acknowledged
        relay.mend()
        again = _store(asker, _payload("U2"))  # the solver sends it again: indexed from the files on disk
        assert isinstance(again, StoreAck) and again.status == "duplicate"
        assert not any("index" in p for p in service._not_ready())
        assert [r.unit_serial for r in service.store.list()] == ["U1", "U2"]
        assert service.store.verify().problems == []
    finally:
        service.close()


def test_a_writer_started_while_the_database_is_away_files_once_it_is_back(
        postgres_cluster: Cluster, postgres_url: str, relay: Relay, tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    relay.cut()
    with caplog.at_level("WARNING", logger="linecal.results"):
        store = ResultStore(tmp_path, database=_through(postgres_url, postgres_cluster, relay), line="l")
    try:
        assert any("starts all the same" in r.getMessage() for r in caplog.records)
        req = store_request("U1")
        files = {k: v.encode() for k, v in req.files.items()}
        with pytest.raises(StoreWriteError, match="cannot reach the record database") as refused:
            store.store(req.record, files)
        assert not refused.value.fatal
        relay.mend()
        assert store.store(req.record, files)[0] is False  # on disk already: indexed now
        assert [r.unit_serial for r in store.list()] == ["U1"]
    finally:
        store.close()


def test_a_database_that_refuses_the_service_stops_it_at_start_without_showing_the_password(
        postgres_cluster: Cluster, postgres_url: str, tmp_path: Path) -> None:
    missing = postgres_cluster.url("no_such_database").replace("linecal@", "linecal:s3cret@")
    with pytest.raises(DataError, match=r"refused the connection: .*does not exist.*pg_hba\.conf") as refused:
        ResultStore(tmp_path, database=missing, line="l")
    assert "s3cret" not in str(refused.value) and "postgresql://linecal@127.0.0.1" in str(refused.value)
    (tmp_path / "results.toml").write_text('database = "mysql://linecal:s3cret@db.plant/records"\n')
    with pytest.raises(ConfigError, match="is not a database linecal keeps records in") as wrong:
        load_toml(tmp_path / "results.toml", ResultsConfig)
    assert "s3cret" not in str(wrong.value)


def test_the_schema_is_migrated_once_however_many_writers_start_together(
        postgres_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(LinecalError, match=r"has no linecal tables yet.*start a results service"):
        RecordIndex(None, postgres_url).list()  # a reader never changes the schema
    stores: list[ResultStore] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def start(line: str) -> None:
        try:
            store = ResultStore(tmp_path / line, database=postgres_url, line=line)
            with lock:
                stores.append(store)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(f"line-{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for store in stores:
        store.close()
    assert errors == [] and len(stores) == 4
    with psycopg.connect(postgres_url) as conn:
        assert conn.execute("SELECT version FROM linecal_schema").fetchall() == [(SCHEMA_VERSION,)]
        assert conn.execute("SELECT count(*) FROM stores").fetchone() == (4,)
    assert main(["results", "migrate", "--database", postgres_url]) == 0
    assert f"at schema version {SCHEMA_VERSION}: 0 row(s)" in capsys.readouterr().out
