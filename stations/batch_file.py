"""The operator's batch file: a file of ``SLOT=SERIAL`` lines (a barcode scanner writes it) that the station
waits for before each run, reads once it holds still, and removes; a bad file is kept as ``<name>.rejected``."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from shared.batch import parse_batch_file
from shared.errors import DataError

log = logging.getLogger("linecal.station")


def _reject(path: Path, reason: str) -> None:
    kept = path.with_name(path.name + ".rejected")
    try:
        os.replace(path, kept)
    except OSError as exc:
        log.error("%s rejected, and it could not be kept as %s (%s): %s", path, kept.name, exc.strerror, reason)
        path.unlink(missing_ok=True)  # never run the same bad file again
        return
    log.error("%s rejected (kept as %s): %s", path, kept.name, reason)


class BatchFile:
    """The operator's batch file, looked at by ``poll``: a file unchanged since the look before is read
    and removed (so each batch runs once); a bad file is renamed ``<name>.rejected`` with the reason
    logged."""

    def __init__(self, path: Path, slots: list[int]) -> None:
        self.path = path
        self.slots = slots
        self._seen: tuple[int, int] | None = None

    def poll(self) -> dict[int, str] | None:
        """The batch in the file if it is there and complete, else None (look again later)."""
        path = self.path
        try:
            st = path.stat()
        except FileNotFoundError:
            self._seen = None
            return None
        now = (st.st_size, st.st_mtime_ns)
        if now != self._seen:  # new or still being written: read it once it holds still
            self._seen = now
            return None
        self._seen = None
        try:
            batch = parse_batch_file(path.read_text(encoding="utf-8"), self.slots, path.name)
        except (DataError, UnicodeDecodeError) as exc:
            _reject(path, str(exc))
            log.info("waiting for the next batch of units in %s (lines SLOT=SERIAL)", path)
            return None
        except OSError as exc:
            _reject(path, f"cannot be read: {exc.strerror}")
            return None
        path.unlink(missing_ok=True)
        return batch.serials
