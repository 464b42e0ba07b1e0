"""A line's audit trail in the plant database: its rows a chain of their own (``trail``: the line's name).

Every writer of the trail (the console, ``linecal console user``) appends under an advisory lock on the trail,
reading the last row and writing the next in that one transaction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import astuple

import psycopg

from services.results.audit_rows import AuditEntry, AuditQuery
from services.results.postgres import schema
from services.results.postgres.link import Link
from shared.chain import GENESIS

_COLUMNS = 'seq, at, "user", role, source, action, target, outcome, detail, prev, hash'
#: The advisory locks of the trails are this class (the other key is the trail's hashtext).
_TRAIL_LOCKS = 0x617564


class PostgresAudit:
    def __init__(self, url: str, trail: str, create: bool) -> None:
        self._trail = trail
        self._create = create
        self._link = Link(url, "linecal audit", self._prepare)
        self.where = f"{self._link.where} (line {trail})"
        self._link.run("opening the audit trail", lambda conn: None)  # a console that cannot audit does not serve

    def _prepare(self, conn: psycopg.Connection) -> None:
        if self._create:
            schema.migrate(conn, self._link.where)
        else:
            schema.check(conn, self._link.where)

    def append(self, make: Callable[[int, str], AuditEntry]) -> AuditEntry:
        def work(conn: psycopg.Connection) -> AuditEntry:
            with conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s, hashtext(%s))", (_TRAIL_LOCKS, self._trail))
                last = conn.execute("SELECT seq, hash FROM audit WHERE trail = %s ORDER BY seq DESC LIMIT 1",
                                    (self._trail,)).fetchone()
                entry = make(*((last[0] + 1, last[1]) if last is not None else (1, GENESIS)))
                conn.execute(f"INSERT INTO audit (trail, {_COLUMNS}) VALUES (%s{', %s' * 11})",
                             (self._trail, *astuple(entry)))
            return entry

        return self._link.run(f"writing to the audit trail {self.where}", work)

    def select(self, query: AuditQuery) -> list[AuditEntry]:
        sql, args = query.sql(_COLUMNS, "%s", ("trail = %s", self._trail))
        return self._link.run(f"reading the audit trail {self.where}",
                              lambda conn: [AuditEntry(*r) for r in conn.execute(sql.encode(), args)])

    def row(self, seq: int) -> AuditEntry | None:
        def work(conn: psycopg.Connection) -> AuditEntry | None:
            found = conn.execute(f"SELECT {_COLUMNS} FROM audit WHERE trail = %s AND seq = %s",
                                 (self._trail, seq)).fetchone()
            return None if found is None else AuditEntry(*found)

        return self._link.run(f"reading the audit trail {self.where}", work)

    def ordered(self) -> list[AuditEntry]:
        query = f"SELECT {_COLUMNS} FROM audit WHERE trail = %s ORDER BY seq"
        return self._link.run(f"reading the audit trail {self.where}",
                              lambda conn: [AuditEntry(*r) for r in conn.execute(query.encode(), (self._trail,))])

    def close(self) -> None:
        self._link.close()
