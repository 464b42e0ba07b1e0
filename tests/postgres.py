"""A throw-away PostgreSQL cluster for the tests: one per test session (per xdist worker), a database per test.

The cluster lives in a temporary directory: ``initdb``, then ``pg_ctl start`` listening on 127.0.0.1 at a free
port (and on a unix socket in that directory only), ``pg_ctl stop`` at the end. It trusts local connections and
does not fsync: it holds nothing anyone needs after the session. PostgreSQL refuses to run as root, so a root
session (CI) runs the server programs as the ``postgres`` user that Debian's package creates (``nobody`` if
there is none) through ``subprocess``'s ``user=``: a plain setuid in the child, no ``su`` and no password.
The directory is made outside pytest's own temporary folder (which is 0700 and root's), owned by that user.

The binaries are found under ``/usr/lib/postgresql/*/bin`` (the newest version), or ``pg_config --bindir``.
Where there are none the tests that need the server are skipped, saying how to install them, unless
``LINECAL_REQUIRE_POSTGRES=1`` (``.ci/run`` sets it): then their absence is an error.
"""

from __future__ import annotations

import os
import pwd
import queue
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import count
from pathlib import Path

#: Set by .ci/run: a missing PostgreSQL fails the tests instead of skipping them.
REQUIRE_ENV = "LINECAL_REQUIRE_POSTGRES"
#: The cluster's superuser (trusted on loopback).
SUPERUSER = "linecal"
INSTALL_HINT = "install Debian's postgresql package (apt-get install postgresql) to run them"


def find_bindir() -> Path | None:
    """The directory of ``initdb``, ``pg_ctl`` and ``postgres``, or None."""
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"),
                   key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0)
    if found:
        return found[-1].parent
    if shutil.which("pg_config") is not None:
        done = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, check=False)
        bindir = Path(done.stdout.strip())
        if done.returncode == 0 and (bindir / "initdb").is_file():
            return bindir
    return None


def required() -> bool:
    return os.environ.get(REQUIRE_ENV, "") == "1"


def _server_user() -> pwd.struct_passwd | None:
    """Whom the server runs as when the tests run as root (None: as the tests' own user)."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            return pwd.getpwnam(name)
        except KeyError:
            continue
    raise RuntimeError("the tests run as root and there is no postgres or nobody user to run PostgreSQL as; "
                       "create one (useradd --system postgres)")


@dataclass
class Cluster:
    """A running cluster; ``url(name)`` is a database's URL, ``create_database()`` makes a new empty one."""

    bindir: Path
    root: Path
    port: int
    _names: count[int] = field(default_factory=lambda: count(1))
    _drops: queue.Queue[str | None] = field(default_factory=queue.Queue)
    _drop_thread: threading.Thread | None = None

    @classmethod
    def start(cls, bindir: Path, port: int) -> Cluster:
        root = Path(tempfile.mkdtemp(prefix="linecal-pg-"))
        cluster = cls(bindir, root, port)
        user = _server_user()
        if user is not None:
            os.chown(root, user.pw_uid, user.pw_gid)
        try:
            cluster._run("initdb", "-D", str(root / "data"), "-U", SUPERUSER, "-A", "trust", "-E", "UTF8",
                         "--locale=C", "--no-sync", "--no-instructions")
            options = (f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off "
                       "-c full_page_writes=off -c max_connections=200")
            cluster._run("pg_ctl", "-D", str(root / "data"), "-l", str(root / "server.log"), "-o", options, "-w",
                         "-t", "60", "start")
        except BaseException:
            shutil.rmtree(root, ignore_errors=True)
            raise
        cluster._drop_thread = threading.Thread(target=cluster._dropper, name="drop test databases", daemon=True)
        cluster._drop_thread.start()
        return cluster

    def _run(self, program: str, *args: str) -> None:
        user = _server_user()
        ids = {} if user is None else {"user": user.pw_uid, "group": user.pw_gid, "extra_groups": []}
        done = subprocess.run([str(self.bindir / program), *args], capture_output=True, text=True, timeout=120,
                              check=False, cwd=self.root, **ids)  # type: ignore[call-overload]
        if done.returncode != 0:
            log = (self.root / "server.log").read_text(errors="replace") if (self.root / "server.log").exists() else ""
            raise RuntimeError(f"{program} failed ({done.returncode}): {done.stderr.strip()} {log[-2000:]}")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def create_database(self, template: str = "template0") -> tuple[str, Callable[[], None]]:
        """A new database, empty or a copy of the database ``template`` of this cluster (which nobody may be
        connected to then): its URL, and what drops it (with whatever is still connected to it)."""
        import psycopg

        name = f"test_{os.getpid()}_{next(self._names)}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name} TEMPLATE {template}".encode())

        return self.url(name), lambda: self._drops.put(name)

    def _dropper(self) -> None:
        """Drop the databases tests are done with, behind them: a test does not wait for its files to go."""
        import psycopg

        while (name := self._drops.get()) is not None:
            with psycopg.connect(self.url(), autocommit=True) as conn:
                conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)".encode())

    def stop(self) -> None:
        self._drops.put(None)
        if self._drop_thread is not None:
            self._drop_thread.join(timeout=60)
        try:
            self._run("pg_ctl", "-D", str(self.root / "data"), "-m", "immediate", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
