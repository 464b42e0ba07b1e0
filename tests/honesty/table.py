"""Print the honesty table (markdown): every parameter class of the records against the simulator's truth
(n, rms error, median u, share within 2u, sd(error/u)), the worst-direction vector errors and the demo's
gyro gains. ``python -m tests.honesty.table`` draws the sample through the line (about a minute on 2
cores); ``--out DIR`` keeps its blocks there and reuses the ones made for the same block; ``--last``
prints the table of the last ``make test-honesty`` from pytest's cache instead."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from tests.honesty.conftest import CACHE_KEY
from tests.honesty.metrics import report
from tests.honesty.world import DEMO, DESIGNED, SAMPLE, collect


def last(cache: Path) -> str | None:
    path = cache / "v" / CACHE_KEY
    return str(json.loads(path.read_text())) if path.is_file() else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, help="keep the blocks here (and reuse those made for the same block)")
    parser.add_argument("--jobs", type=int, default=None, help="blocks run at once (default 2)")
    parser.add_argument("--last", action="store_true", help="the last test session's table, from pytest's cache")
    parser.add_argument("--cache", type=Path, default=Path(".pytest_cache"), help="pytest's cache directory")
    args = parser.parse_args(argv)
    if args.last:
        text = last(args.cache)
        if text is None:
            print(f"no honesty table in {args.cache}; run `make test-honesty` first", file=sys.stderr)
            return 1
        print(text)
        return 0
    with tempfile.TemporaryDirectory(prefix="linecal-honesty-") as tmp:
        root = args.out or Path(tmp)
        start = time.monotonic()
        units = collect((*SAMPLE, DESIGNED), root, jobs=args.jobs, reuse=args.out is not None)
        wall = time.monotonic() - start
        sample = [u for u in units if u.block != DESIGNED.name]
        demo = [u for u in units if u.block == DEMO.name]
        print(report(sample, demo, [u for u in units if u.block == DESIGNED.name]))
        print(f"\nthe harness drew {len(units)} units in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
