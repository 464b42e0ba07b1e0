"""The plant database as a back-end of ``services.results.database``: its index and its audit trails."""

from __future__ import annotations

from pathlib import Path

from services.results.database import AuditDatabase, IndexDatabase
from services.results.postgres.audit import PostgresAudit
from services.results.postgres.index import PostgresIndex


class PostgresBackend:
    def __init__(self, url: str) -> None:
        self.url = url

    def open_index(self, out: Path | None, line: str | None, writer: bool, migrate: bool) -> IndexDatabase:
        return PostgresIndex(self.url, out.resolve() if out is not None else None, line, writer, migrate)

    def open_audit(self, path: Path, trail: str, create: bool) -> AuditDatabase:
        return PostgresAudit(self.url, trail, create)
