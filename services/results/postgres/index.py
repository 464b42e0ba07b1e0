"""The results index in the plant database: each line's rows a chain of their own, each line's store saying where
its files are.

A results service writes its line's rows (``line``); it registers its store (this host and its results
directory) when it connects, and moves it when it is started elsewhere: the rows keep their paths relative to
the store's directory. Appending reads the line's last row and writes the next under an advisory lock on the
line, so two writers of one line (a service and a plot worker's digests never conflict; a second service of
the same line by mistake) cannot fork the chain. A reader without a line sees every line's rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import astuple
from datetime import UTC, datetime
from pathlib import Path

import psycopg

from services.results.database import DatabaseError, IndexRow, this_host
from services.results.index import INDEX_VERSION, ChainedRow, Filing, chained
from services.results.postgres import schema
from services.results.postgres.link import Link
from shared.chain import GENESIS

_COLUMNS = "seq, unit_serial, run_id, station, line, verdict, ended_at, path, stored_at, digests, prev, hash"
_ROW = ("c.unit_serial, c.run_id, c.station, c.line, c.verdict, c.ended_at, c.path, s.out, s.host "
        "FROM calibrations c JOIN stores s ON s.line = c.store")
#: The advisory locks of the lines' chains are this class (the other key is the line's hashtext).
_CHAIN_LOCKS = 0x636861


class PostgresIndex:
    def __init__(self, url: str, out: Path | None, line: str | None, writer: bool, migrate: bool) -> None:
        if writer and (line is None or out is None):
            raise ValueError("a writer of the plant database files for one line, from one results directory")
        self._out, self._line, self._writer, self._migrate = out, line, writer, migrate
        self._link = Link(url, "linecal results", self._prepare)
        self.where = self._link.where
        self.version = INDEX_VERSION

    def _prepare(self, conn: psycopg.Connection) -> None:
        if self._migrate:
            schema.migrate(conn, self.where)
        else:
            schema.check(conn, self.where)
        if self._writer:
            assert self._out is not None and self._line is not None
            # the line's files are here from now on; the rows' paths are relative to it, so they follow
            conn.execute("INSERT INTO stores (line, host, out, since) VALUES (%s, %s, %s, %s) ON CONFLICT (line) DO "
                         "UPDATE SET host = excluded.host, out = excluded.out, since = excluded.since "
                         "WHERE (stores.host, stores.out) IS DISTINCT FROM (excluded.host, excluded.out)",
                         (self._line, this_host(), str(self._out), datetime.now(UTC).isoformat()))

    def connect(self) -> None:
        """Connect now (and migrate, register the store): the caller learns at once whether the database is there."""
        self._link.run("opening the record database", lambda conn: None)

    def _writing(self) -> str:
        if self._line is None:
            raise DatabaseError("this look-up reads every line and files for none", transient=False)
        return self._line

    def file(self, filing: Filing, digests: dict[str, str]) -> ChainedRow | None:
        line = self._writing()

        def work(conn: psycopg.Connection) -> ChainedRow | None:
            with conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s, hashtext(%s))", (_CHAIN_LOCKS, line))
                have = conn.execute("SELECT 1 FROM calibrations WHERE store = %s AND unit_serial = %s AND run_id = %s",
                                    (line, filing.unit_serial, filing.run_id)).fetchone()
                row = None
                if have is None:
                    last = conn.execute("SELECT seq, hash FROM calibrations WHERE store = %s ORDER BY seq DESC LIMIT 1",
                                        (line,)).fetchone()
                    seq, prev = (last[0] + 1, last[1]) if last is not None else (1, GENESIS)
                    row = chained(filing, digests, seq, prev)
                    conn.execute(f"INSERT INTO calibrations (store, {_COLUMNS}) VALUES (%s{', %s' * 12})",
                                 (line, *astuple(row)))
                self._keep(conn, line, filing.unit_serial, filing.run_id, digests)
            return row

        return self._link.run(f"filing unit {filing.unit_serial} run {filing.run_id}", work)

    @staticmethod
    def _keep(conn: psycopg.Connection, line: str, serial: str, run_id: str, digests: dict[str, str]) -> None:
        # DO NOTHING: a digest, once kept, is what was filed; storing the run again must not bless edited files
        with conn.cursor() as cur:
            cur.executemany("INSERT INTO files (store, unit_serial, run_id, name, sha256) VALUES (%s, %s, %s, %s, %s) "
                            "ON CONFLICT DO NOTHING",
                            [(line, serial, run_id, name, digest) for name, digest in sorted(digests.items())])

    def add_digests(self, serial: str, run_id: str, digests: dict[str, str]) -> None:
        line = self._writing()
        self._link.run(f"keeping the digests of unit {serial} run {run_id}",
                       lambda conn: self._keep(conn, line, serial, run_id, digests))

    def snapshot(self) -> tuple[list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
        line = self._writing()

        def work(conn: psycopg.Connection) -> tuple[list[ChainedRow], dict[tuple[str, str], dict[str, str]]]:
            with conn.transaction():
                conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")  # rows and digests of one moment
                rows = [ChainedRow(*r) for r in conn.execute(
                    f"SELECT {_COLUMNS} FROM calibrations WHERE store = %s ORDER BY seq", (line,))]
                kept: dict[tuple[str, str], dict[str, str]] = {}
                for serial, run_id, name, digest in conn.execute(
                        "SELECT unit_serial, run_id, name, sha256 FROM files WHERE store = %s", (line,)):
                    kept.setdefault((serial, run_id), {})[name] = digest
            return rows, kept

        return self._link.run(f"reading line {line}'s index", work)

    def _scope(self) -> tuple[str, tuple[str, ...]]:
        return ("c.store = %s", (self._line,)) if self._line is not None else ("TRUE", ())

    def rows(self, serial: str | None) -> list[IndexRow]:
        where, args = self._scope()
        if serial is not None:
            where, args = f"{where} AND c.unit_serial = %s", (*args, serial)
        query = f"SELECT {_ROW} WHERE {where} ORDER BY c.ended_at COLLATE \"C\", c.unit_serial COLLATE \"C\""
        return self._link.run("looking up the index",
                              lambda conn: [IndexRow(*r) for r in conn.execute(query.encode(), args)])

    def passed(self, serials: Sequence[str]) -> set[str]:
        where, args = self._scope()
        query = (f"SELECT DISTINCT c.unit_serial FROM calibrations c WHERE {where} AND c.verdict = 'PASS' AND "
                 "c.unit_serial = ANY(%s)")
        return self._link.run("looking up passed units",
                              lambda conn: {r[0] for r in conn.execute(query.encode(), (*args, list(serials)))})

    def close(self) -> None:
        self._link.close()
