"""The chaos soak's table as markdown, from the row its last run left in pytest's cache:
``python -m tests.soak.table`` after ``make test-soak``."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tests.soak.conftest import CACHE_KEY


@dataclass
class Soak:
    """What the soak saw: the runs the stations started and what became of each, and every service's mean
    resident memory over the soak's first and last tenth, MiB: ``(RSS first, RSS last, anonymous first,
    anonymous last)``."""

    seed: int
    stations: int
    routine: str
    window_s: float
    fed_s: float
    wall_s: float
    runs: int
    filed: int
    never_measured: int
    other_reason: int
    lost: int
    duplicated: int
    half_written: int
    memory_mib: dict[str, tuple[float, float, float, float]] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    #: What shows that the faults took hold, counted in the logs.
    took: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    #: Every sample of each service's processes, ``(time since the start in s, pid, RSS bytes, anonymous
    #: bytes)``: a process that grows told from one started again.
    memory_by_process: dict[str, list[tuple[float, int, int, int]]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def markdown(s: Soak) -> str:
    out = [f"Chaos soak, seed {s.seed}: {s.stations} simulated stations on `{s.routine}`, {len(s.faults)} fault "
           f"steps in the first {s.window_s:g} s, batches for {s.fed_s:g} s, {s.wall_s:g} s in all.", "",
           "| runs | filed | ended with a reason (units never measured) | ended with another reason | lost "
           "| duplicated | half-written |", "|---|---|---|---|---|---|---|",
           f"| {s.runs} | {s.filed} | {s.never_measured} | {s.other_reason} | {s.lost} | {s.duplicated} "
           f"| {s.half_written} |", "",
           "| service | RSS, first tenth (MiB) | RSS, last tenth (MiB) | growth | anonymous, first tenth (MiB) "
           "| anonymous, last tenth (MiB) | growth |", "|---|---|---|---|---|---|---|"]
    for service, (first, last, anon_first, anon_last) in s.memory_mib.items():
        out.append(f"| {service} | {first:.1f} | {last:.1f} | {(last - first) / first:+.1%} | {anon_first:.1f} "
                   f"| {anon_last:.1f} | {(anon_last - anon_first) / anon_first:+.1%} |")
    out += ["", "Faults (time since the soak's start):", ""] + [f"- {f}" for f in s.faults]
    out += ["", "The faults took hold: " + "; ".join(f"{k} {v}" for k, v in s.took.items())]
    if s.problems:
        out += ["", "Problems:", ""] + [f"- {p}" for p in s.problems]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cache", type=Path, default=Path(".pytest_cache"), help="pytest's cache directory")
    args = parser.parse_args(argv)
    path = args.cache / "v" / CACHE_KEY
    if not path.is_file():
        print(f"no soak table in {args.cache}; run `make test-soak` first", file=sys.stderr)
        return 1
    raw = json.loads(path.read_text())
    raw["memory_mib"] = {k: tuple(v) for k, v in raw["memory_mib"].items()}
    print(markdown(Soak(**raw)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
