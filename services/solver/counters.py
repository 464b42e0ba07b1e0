"""The solver's counters (its status), counted from any of its threads."""

from __future__ import annotations

import threading

NAMES = ("runs_fitted", "runs_filed", "runs_failed", "units_fitted", "units_filed", "units_rejected", "units_failed",
         "batches", "batches_split", "runs_fetched", "fetches_failed", "reports_repeated", "runs_not_owned",
         "runs_verified", "verifications_timed_out", "verifications_early", "verifications_ignored",
         "repairs_answered", "repairs_unanswered", "verifications_ended", "fitted_reports_repeated")


class Counters:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(NAMES, 0)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._counts[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)
