"""Monte-Carlo figures of the reported uncertainties, as a markdown table (docs/montecarlo.md).

For each case (the test suite's, tests/services/calibration/montecarlo.py) many noisy datasets of one
known unit are fitted as one batch; the table gives, per kind of parameter, the reported standard
deviation over the empirical one (per parameter: RMS of the reported sd over the fits, divided by the
sample sd of the estimates; the lowest and highest over the parameters of that kind) and the share of
95 % intervals ``estimate +- 1.96 sd`` that hold the true value (pooled over the fits and parameters of
that kind). The test suite asserts 0.9-1.1 and 0.93-0.97 for every case but the last.

    python -m bench.montecarlo [--fits N] [--seed S]
"""

from __future__ import annotations

import argparse
import time

from services.calibration.field import FieldFitter
from services.calibration.gyro import GyroFitter
from tests.services.calibration.montecarlo import CASES, SEED, UNASSERTED, Fitters, figures, run_case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fits", type=int, default=None,
                        help="fits per case (default: the test suite's, 4096 accel/mag and 2000 gyro)")
    parser.add_argument("--seed", type=int, default=SEED, help=f"random seed (default: the test suite's, {SEED})")
    args = parser.parse_args()
    if args.fits is not None and args.fits < 3:
        parser.error(f"--fits {args.fits}: expected at least 3 fits per case to estimate a spread")
    fitters = Fitters(FieldFitter(), GyroFitter())
    print(f"seed {args.seed}; sd ratio = reported / empirical per parameter (lowest-highest of the kind); "
          "coverage of +-1.96 sd pooled over the kind")
    print()
    print("| case | parameters | fits | sd ratio | 95 % coverage | asserted |")
    print("|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    for case in (*CASES, *UNASSERTED):
        n = case.fits if args.fits is None else args.fits
        for k in figures(run_case(case, n, args.seed, fitters)):
            lo, hi = float(k.sd_ratio.min()), float(k.sd_ratio.max())
            ratio = f"{lo:.3f}" if len(k.sd_ratio) == 1 else f"{lo:.3f}-{hi:.3f}"
            print(f"| {case.name} | {k.kind} ({', '.join(k.names)}) | {k.n_fits} | {ratio} | {k.coverage:.3f} | "
                  f"{'yes' if case in CASES else 'no'} |")
    print()
    print(f"({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
