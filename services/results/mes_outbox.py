"""The records waiting for the plant's MES, on disk: one JSON file per record, written atomically, named so
that they sort in the order they were filed. A restart finds them and the pushes go on; a record the MES
refused for good moves to the dead-letter folder with the reason."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.atomic import write_text_atomic
from shared.records import CalibrationRecord

log = logging.getLogger("linecal.results.mes")


def record_id(record: CalibrationRecord) -> str:
    """The record's id on the line: the same for every push of it, so that the MES can take a repeated push
    as the one it has (line, run and unit name one filing; the store files a unit once per run)."""
    return f"{record.line}/{record.run_id}/{record.unit_serial}"


@dataclass(frozen=True)
class Entry:
    path: Path
    record_id: str
    #: The request's body as it is sent.
    body: bytes


class Outbox:
    def __init__(self, folder: Path, dead_letter: Path) -> None:
        self.folder = folder
        self.dead_letter_folder = dead_letter
        for d in (folder, dead_letter):
            d.mkdir(parents=True, exist_ok=True)

    def add(self, record: CalibrationRecord) -> Path:
        """Keep ``record`` until it is pushed (fsynced: a record filed is a record pushed, whenever it stops)."""
        rid = record_id(record)
        doc = {"record_id": rid, "filed_at": datetime.now(UTC).isoformat(timespec="seconds"),
               "record": record.model_dump(mode="json")}
        # the time first, so that names sort in filing order; serial and run are safe in a file name
        path = self.folder / f"{time.time_ns():020d}-{record.unit_serial}-{record.run_id}.json"
        write_text_atomic(path, json.dumps(doc, sort_keys=True) + "\n")
        return path

    def pending(self) -> list[Path]:
        """The records waiting, oldest first (an atomic write's temporary file is not one)."""
        try:
            names = sorted(n for n in os.listdir(self.folder) if n.endswith(".json") and not n.startswith("."))
        except FileNotFoundError:
            return []
        return [self.folder / n for n in names]

    def read(self, path: Path) -> Entry:
        """The entry of ``path``; ``ValueError`` when it is not one (written by hand, or damaged)."""
        doc = json.loads(path.read_bytes())
        if not isinstance(doc, dict) or not isinstance(doc.get("record_id"), str) or \
                not isinstance(doc.get("record"), dict):
            raise ValueError("expected a JSON object with record_id and record")
        body = {"record_id": doc["record_id"], "record": doc["record"]}
        return Entry(path, doc["record_id"], json.dumps(body, sort_keys=True).encode())

    def done(self, path: Path) -> None:
        path.unlink(missing_ok=True)

    def dead_letter(self, path: Path, reason: str, detail: dict[str, Any]) -> Path:
        """Move the entry to the dead-letter folder with why it was refused (written whole before the outbox's
        copy goes: a stop in between leaves it in both, pushed again, never in neither)."""
        try:
            doc: Any = json.loads(path.read_bytes())
        except (OSError, ValueError):
            doc = {"unreadable": path.read_bytes().decode("utf-8", "replace")} if path.exists() else {}
        if not isinstance(doc, dict):
            doc = {"unreadable": doc}
        doc.update({"dead_letter_reason": reason, "dead_lettered_at": datetime.now(UTC).isoformat(timespec="seconds"),
                    **detail})
        dest = self.dead_letter_folder / path.name
        write_text_atomic(dest, json.dumps(doc, sort_keys=True, indent=1) + "\n")
        path.unlink(missing_ok=True)
        return dest

    def dead_letters(self) -> list[Path]:
        return sorted(p for p in self.dead_letter_folder.glob("*.json") if not p.name.startswith("."))
