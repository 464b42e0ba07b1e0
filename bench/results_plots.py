"""Many units finishing together: time until the results service has acknowledged every record, and until
every unit's plots are written (the report's figures 5-9, about 0.75 s of matplotlib per unit).

One router, the results service and the solver's delivery in this process (the plots in the service's
worker processes). ``--in-flight`` and ``--plot-processes`` set the delivery's concurrency and the
service's pool; left out, each side's defaults apply, so the same script measures an older tree too.

    python -m bench.results_plots [--units 64] [--in-flight N] [--plot-processes N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from linecal.netutil import free_loopback_endpoint
from services.results.service import ResultsConfig, ResultsService
from services.solver.delivery import Delivery
from shared.bus import BusConfig, open_session
from tests.services.results.units import store_request


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=64)
    ap.add_argument("--in-flight", type=int, help="records the delivery sends at once (default: its own)")
    ap.add_argument("--plot-processes", type=int, help="the results service's plot workers (default: its own)")
    args = ap.parse_args()
    endpoint = free_loopback_endpoint()
    router = open_session(BusConfig(mode="router", listen=[endpoint]))
    sessions = [open_session(BusConfig(connect=[endpoint])) for _ in range(2)]
    requests = [store_request(f"B{i:03d}", seed=i) for i in range(args.units)]
    with tempfile.TemporaryDirectory() as tmp:
        extra: dict[str, Any] = {} if args.plot_processes is None else {"plot_processes": args.plot_processes}
        service = ResultsService(sessions[0], ResultsConfig(line="bench", out=Path(tmp) / "out", plots=True, **extra))
        kw: dict[str, Any] = {} if args.in_flight is None else {"max_in_flight": args.in_flight}
        delivery = Delivery(sessions[1], "bench", timeout_s=120.0, **kw)
        warm = store_request("WARM", seed=-1 % 2**32)
        delivery.submit(warm)  # the first record pays for the workers' start; not measured
        assert delivery.wait_until(lambda: delivery.counters["acked"] == 1, 120)
        t0 = time.monotonic()
        for req in requests:
            delivery.submit(req, t0)
        ok = delivery.wait_until(lambda: delivery.counters["acked"] == args.units + 1, 600)
        took = time.monotonic() - t0
        if hasattr(service, "wait_plots"):  # plots follow the acknowledgement
            ok = service.wait_plots(600) and ok
        plotted = time.monotonic() - t0
        lat = sorted(list(delivery.latency_s)[1:])
        pngs = len(list((Path(tmp) / "out").glob("B*/*/*.png")))
        delivery.close()
        service.close()
    for s in sessions:
        s.close()
    router.close()
    print(f"{args.units} units, in flight {args.in_flight or 'default'}, plot processes "
          f"{args.plot_processes or 'default'} ({os.cpu_count()} cores): all acknowledged in {took:.1f} s, "
          f"all {pngs} plots written in {plotted:.1f} s ({'ok' if ok else 'INCOMPLETE'}); submit-to-ack median "
          f"{lat[len(lat) // 2]:.1f} s, last {lat[-1]:.1f} s")


if __name__ == "__main__":
    main()
