"""One connection to the plant database, made again when it broke, and psycopg's errors in linecal's terms.

Nothing here waits long: connecting gives up after ``CONNECT_TIMEOUT_S`` (unless the URL says otherwise) and a
statement after ``STATEMENT_TIMEOUT_S``, so a database that hangs fails a filing (which waits and is sent
again) instead of holding the results service.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import psycopg
from psycopg.conninfo import conninfo_to_dict, make_conninfo

from services.results.database import DatabaseError, redacted

T = TypeVar("T")

CONNECT_TIMEOUT_S = 5
STATEMENT_TIMEOUT_S = 30
#: SQLSTATE classes of failures that pass by themselves: connection exceptions, transactions rolled back by a
#: conflict (serialization, deadlock), insufficient resources (a full disk), operator intervention (a server
#: shutting down or starting).
_TRANSIENT_CLASSES = frozenset({"08", "40", "53", "57"})
#: What to check, by SQLSTATE class, for failures someone has to fix.
_FIXES = {
    "28": "check the user and password (in the URL, PGPASSWORD or ~/.pgpass) and the server's pg_hba.conf",
    "3D": "create the database (createdb) or correct its name in the `database` URL",
    "42": "the database user needs the rights to create and use linecal's tables in that database "
          "(e.g. make it the database's owner)",
}
#: How libpq words the connection failures that are someone's to fix (it gives them no SQLSTATE).
_REFUSED_LOGIN = ("authentication failed", "no pg_hba.conf entry", "does not exist", "password is required",
                  "invalid connection option", "invalid URI", "invalid integer value")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def translate(exc: psycopg.Error, doing: str, where: str) -> DatabaseError:
    """``exc`` as a ``DatabaseError`` that says what failed, where (the URL without password) and what to do."""
    state = exc.sqlstate or ""
    reason = _first_line(exc)
    if not state and isinstance(exc, psycopg.OperationalError):
        if any(text in reason for text in _REFUSED_LOGIN):
            return DatabaseError(f"{doing}: the record database {where} refused the connection: {reason}; check "
                                 "the `database` URL (user, database name), the password (in the URL, PGPASSWORD "
                                 "or ~/.pgpass) and the server's pg_hba.conf", transient=False)
        return DatabaseError(f"{doing}: cannot reach the record database {where}: {reason}; check that PostgreSQL "
                             "runs there and accepts connections from this host (listen_addresses, pg_hba.conf, a "
                             "firewall); what waits to be filed is sent again", transient=True)
    if state[:2] in _TRANSIENT_CLASSES:
        return DatabaseError(f"{doing}: the record database {where} failed ({state}): {reason}; it may pass by "
                             "itself (the server restarting, its disk full): what waits to be filed is sent again",
                             transient=True)
    fix = _FIXES.get(state[:2], "see the server's log for the statement that failed")
    return DatabaseError(f"{doing}: the record database {where} failed ({state or type(exc).__name__}): {reason}; "
                         f"{fix}", transient=False)


class Link:
    """A connection made on first use and again after it broke; ``on_connect`` runs on each new one (checking
    the schema, registering the line's store) before it is used."""

    def __init__(self, url: str, application: str, on_connect: Callable[[psycopg.Connection], None]) -> None:
        self.url = url
        self.where = redacted(url)
        self._application = application
        self._on_connect = on_connect
        self._conn: psycopg.Connection | None = None

    def _connect(self) -> psycopg.Connection:
        try:
            params = conninfo_to_dict(self.url)
        except psycopg.ProgrammingError as exc:
            raise DatabaseError(f"the `database` URL {self.where} cannot be read: {_first_line(exc)}; expected "
                                "postgresql://USER@HOST:PORT/DBNAME", transient=False) from exc
        defaults = {"connect_timeout": str(CONNECT_TIMEOUT_S), "application_name": self._application}
        conn = psycopg.connect(make_conninfo(self.url, **{k: v for k, v in defaults.items() if k not in params}),
                               autocommit=True)
        try:
            conn.execute(f"SET statement_timeout = '{STATEMENT_TIMEOUT_S}s'")
            self._on_connect(conn)
        except BaseException:
            conn.close()
            raise
        return conn

    def run(self, doing: str, work: Callable[[psycopg.Connection], T]) -> T:
        """``work`` on the connection (made first if need be); a driver error comes back as ``DatabaseError``,
        and a connection it broke is dropped, to be made again by the next call."""
        try:
            if self._conn is None or self._conn.closed:
                self._conn = self._connect()
            return work(self._conn)
        except psycopg.Error as exc:
            if self._conn is not None and (self._conn.broken or self._conn.closed):
                self.close()
            raise translate(exc, doing, self.where) from exc

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None
