"""The solver's counters (its status), counted from any of its threads, and the latest runs it failed with
their reasons (an operator asks ``linecal solver --status`` why a run was not filed)."""

from __future__ import annotations

import threading
from collections import deque

NAMES = ("runs_fitted", "runs_filed", "runs_failed", "units_fitted", "units_filed", "units_rejected", "units_failed",
         "batches", "batches_split", "runs_fetched", "fetches_failed", "reports_repeated", "runs_not_owned",
         "runs_verified", "verifications_timed_out", "verifications_early", "verifications_ignored",
         "repairs_answered", "repairs_unanswered", "verifications_ended", "fitted_reports_repeated")
#: Failed runs remembered for the status, the latest.
FAILURES_KEPT = 32


class Counters:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(NAMES, 0)
        self._failures: deque[dict[str, str]] = deque(maxlen=FAILURES_KEPT)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._counts[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def failed(self, station: str, run_id: str, reason: str) -> None:
        """A run failed: kept with its reason for the status (the latest ``FAILURES_KEPT``)."""
        with self._lock:
            self._failures.append({"station": station, "run_id": run_id, "reason": reason})

    def failures(self) -> list[dict[str, str]]:
        """The latest failed runs, oldest first."""
        with self._lock:
            return list(self._failures)
