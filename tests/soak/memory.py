"""Resident memory of the line's processes over the soak, sampled from /proc (each process with its children:
the results service's plot workers are its memory too). Each sample keeps the whole resident set (RSS) and
its anonymous part (``RssAnon``: what the process allocated itself, without the pages of shared libraries and
other files it maps, which the kernel shares between processes and may drop)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

#: How often the processes are looked at, seconds.
SAMPLE_EVERY_S = 1.0


def _status_kib(status: str, name: str) -> int | None:
    return next((int(line.split()[1]) for line in status.splitlines() if line.startswith(name + ":")), None)


def rss_bytes(pid: int) -> tuple[int, int] | None:
    """The resident set of ``pid`` and all its descendants, and its anonymous part, in bytes; None if it is
    gone."""
    total = anon = 0
    todo = [pid]
    seen: set[int] = set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            status = Path(f"/proc/{p}/status").read_text()
            children = [int(c) for t in Path(f"/proc/{p}/task").iterdir()
                        for c in (t / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            if p == pid:
                return None
            continue
        rss, rss_anon = _status_kib(status, "VmRSS"), _status_kib(status, "RssAnon")
        if rss is None or rss_anon is None:  # a zombie: no memory of its own
            if p == pid:
                return None
            continue
        total += rss * 1024
        anon += rss_anon * 1024
        todo += children
    return total, anon


@dataclass
class Memory:
    """Samples the processes ``pids`` names (a service's current process, looked up at each sample: a restarted
    one is followed) every ``SAMPLE_EVERY_S``: ``samples`` holds ``(time since start in s, service, RSS bytes,
    anonymous bytes)``, the mean of one process for a service of several (the stations); ``by_pid`` each
    process's own ``(time, pid, RSS bytes, anonymous bytes)``, to tell a process that grows from one started
    again."""

    pids: Callable[[], dict[str, list[int]]]
    samples: list[tuple[float, str, int, int]] = field(default_factory=list)
    by_pid: dict[str, list[tuple[float, int, int, int]]] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _t0: float = 0.0

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="soak-memory", daemon=True)
        self._thread.start()

    def stop(self) -> float:
        """Stop sampling; the seconds sampled."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        return time.monotonic() - self._t0

    def _loop(self) -> None:
        while not self._stop.is_set():
            now_s = time.monotonic() - self._t0
            for service, pids in self.pids().items():
                found = [(pid, *b) for pid in pids if (b := rss_bytes(pid)) is not None]
                self.by_pid.setdefault(service, []).extend((round(now_s, 1), *f) for f in found)
                if found:
                    self.samples.append((now_s, service, sum(f[1] for f in found) // len(found),
                                         sum(f[2] for f in found) // len(found)))
            self._stop.wait(SAMPLE_EVERY_S)

    def tenths(self, span_s: float, anonymous: bool = False) -> dict[str, tuple[float, float]]:
        """Each service's mean resident memory (``anonymous``: its anonymous part), MiB, over the first and the
        last tenth of ``span_s``."""
        out: dict[str, tuple[float, float]] = {}
        for service in dict.fromkeys(s[1] for s in self.samples):
            mine = [(t, anon if anonymous else rss) for t, name, rss, anon in self.samples if name == service]
            first = [b for t, b in mine if t <= 0.1 * span_s]
            last = [b for t, b in mine if t >= 0.9 * span_s]
            if first and last:
                out[service] = (sum(first) / len(first) / 2**20, sum(last) / len(last) / 2**20)
        return out
