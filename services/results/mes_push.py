"""Pushes every filed record to the plant's MES: an HTTP POST of JSON from a thread of its own, from the
outbox on disk (``services.results.mes_outbox``), so filing never waits for the MES and a restart resumes
the pushes.

Each request carries the record's id (``Idempotency-Key`` header and ``record_id`` in the body): a push
repeated after a lost answer or a restart names the same record, and the MES keeps it once. The records go
in filing order, one at a time; a push that fails for a while holds the ones behind it:

- 2xx: accepted, the record leaves the outbox; 409 (the MES has that id already) counts the same;
- no connection, a timeout, 408, 425, 429 or 5xx: tried again after ``retry_first_s``, doubling up to
  ``retry_max_s``;
- any other 4xx: refused for good; the record moves to the dead-letter folder with the answer's status and
  text, and the next one is pushed.
"""

from __future__ import annotations

import logging
import threading
import urllib.error
import urllib.request
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from services.results.mes_config import MesConfig
from services.results.mes_outbox import Outbox
from shared.logtext import LOGGED_REASON, printable
from shared.records import CalibrationRecord
from shared.version import __version__

log = logging.getLogger("linecal.results.mes")

#: 4xx answers that say "later", not "never".
RETRY_4XX = frozenset({408, 425, 429})
#: What of a refusal's answer is kept with the dead letter.
DETAIL_BYTES = 2048
#: How often an empty outbox is looked at again: a dead letter moved back by hand is pushed within this.
RESCAN_S = 30.0


@dataclass(frozen=True)
class _Answer:
    status: int | None  # None: no answer (no connection, a timeout)
    text: str


class MesPusher:
    """``outbox`` holds what waits; ``counters`` counts ``accepted``, ``retried``, ``dead_lettered`` and
    ``queue_errors`` (a record that could not be put in the outbox: logged, filing goes on)."""

    def __init__(self, config: MesConfig, results_dir: Path) -> None:
        self.config = config
        self.outbox = Outbox(config.outbox(results_dir), config.dead_letter(results_dir))
        self.counters: Counter[str] = Counter()
        # no proxy from the environment: the MES is reached the way the file says, whatever the shell had set
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        self._wake = threading.Event()
        self._closing = threading.Event()
        waiting = len(self.outbox.pending())
        if waiting:
            log.info("%d record(s) from before the start wait for the MES at %s; pushing them", waiting, config.url)
        self._thread = threading.Thread(target=self._loop, name="results mes push", daemon=True)
        self._thread.start()

    def submit(self, record: CalibrationRecord) -> None:
        """Queue a filed record for the MES (from the writer thread: one small fsynced file, no network)."""
        try:
            self.outbox.add(record)
        except OSError as exc:  # the record is filed: its hand-off is what fails, and says so
            self.counters["queue_errors"] += 1
            log.error("the record of unit %s run %s is filed but cannot wait for the MES in %s (%s); free space "
                      "there, then push it by hand", record.unit_serial, record.run_id, self.outbox.folder,
                      exc.strerror or exc)
            return
        self._wake.set()

    def waiting(self) -> int:
        return len(self.outbox.pending())

    def _loop(self) -> None:
        backoff_s = self.config.retry_first_s
        while not self._closing.is_set():
            entries = self.outbox.pending()
            if not entries:
                self._wake.wait(RESCAN_S)
                self._wake.clear()
                continue
            for path in entries:
                if self._closing.is_set():
                    return
                if self._push(path):
                    backoff_s = self.config.retry_first_s
                    continue
                self.counters["retried"] += 1
                self._closing.wait(backoff_s)  # the MES is down or busy: the same record, later
                backoff_s = min(backoff_s * 2, self.config.retry_max_s)
                break

    def _push(self, path: Path) -> bool:
        """One push of the entry at ``path``; False when it is to be tried again."""
        try:
            entry = self.outbox.read(path)
        except FileNotFoundError:
            return True  # taken out of the outbox by hand meanwhile
        except (OSError, ValueError) as exc:
            self._dead_letter(path, f"the outbox file cannot be read as a record: {exc}", {})
            return True
        answer = self._post(entry.record_id, entry.body)
        if answer.status is not None and (200 <= answer.status < 300 or answer.status == 409):
            self.outbox.done(path)
            self.counters["accepted"] += 1
            log.info("record %s pushed to the MES (%d)", entry.record_id, answer.status)
            return True
        if answer.status is not None and 400 <= answer.status < 500 and answer.status not in RETRY_4XX:
            self._dead_letter(path, f"the MES refused it: HTTP {answer.status}: {answer.text}",
                              {"http_status": answer.status, "response": answer.text})
            return True
        why = f"HTTP {answer.status}: {answer.text}" if answer.status is not None else answer.text
        log.warning("pushing record %s to the MES at %s failed (%s); tried again later", entry.record_id,
                    self.config.url, printable(why, LOGGED_REASON))
        return False

    def _dead_letter(self, path: Path, reason: str, detail: dict[str, object]) -> None:
        try:
            dest = self.outbox.dead_letter(path, reason, detail)
        except OSError as exc:
            log.error("record %s cannot be moved to the dead-letter folder (%s); it stays in the outbox",
                      path.name, exc.strerror or exc)
            return
        self.counters["dead_lettered"] += 1
        log.error("record %s goes to the dead-letter folder %s: %s", path.name, dest, printable(reason, LOGGED_REASON))

    def _post(self, record_id: str, body: bytes) -> _Answer:
        request = urllib.request.Request(self.config.url, data=body, method="POST", headers={
            "Content-Type": "application/json", "Idempotency-Key": record_id, "User-Agent": f"linecal/{__version__}"})
        try:
            with self._opener.open(request, timeout=self.config.timeout_s) as response:
                return _Answer(int(response.status), _text(response.read(DETAIL_BYTES)))
        except urllib.error.HTTPError as exc:
            with exc:
                return _Answer(int(exc.code), _text(exc.read(DETAIL_BYTES)))
        except (urllib.error.URLError, OSError) as exc:  # refused, reset, unreachable, timed out
            reason = getattr(exc, "reason", exc)
            return _Answer(None, f"no answer: {reason}")

    def close(self) -> None:
        """Stop pushing (what waits stays in the outbox for the next start)."""
        self._closing.set()
        self._wake.set()
        self._thread.join(timeout=self.config.timeout_s + 10)


def _text(data: bytes) -> str:
    return data.decode("utf-8", "replace").strip()
