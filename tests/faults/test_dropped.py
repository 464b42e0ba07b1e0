"""Sample blocks dropped on the way: the router passes at most a few of one station's sample blocks a
second to the solver (Zenoh's downsampling, egress), while another station runs untouched. The run with
holes is filed complete: the solver asks the station's retention for exactly the blocks it lacks (query
replies are no puts: the downsampling does not touch them). Never filed from partial data."""

from __future__ import annotations

import json
import re
from collections.abc import Callable

from shared.wire.keys import LineKeys
from tests.deploy.procs import Proc
from tests.faults.line import Line, Outcome

Record = Callable[[Outcome], Outcome]
KEYS = LineKeys("line-a")
#: Sample blocks a second let through to the solver (a station sends about 30 per slot).
PASSED_HZ = 2.0


def test_sample_blocks_dropped_on_the_way(line: Line, record: Record) -> None:
    conf = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{line.port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "downsampling": [{"id": "drop-sim-01-samples", "messages": ["put"], "flows": ["egress"],
                          "rules": [{"key_expr": KEYS.station("sim-01", "samples"), "freq": PASSED_HZ}]}],
    }
    router_file = line.deploy / "router-drops.json5"
    router_file.write_text(json.dumps(conf))
    line.router = line._start(Proc("router", "--config", str(router_file), name="router"))
    line.router.wait_for("router ready")
    line.start_results(wait=False)
    solver = line.start_solver()
    assert line.results is not None
    line.results.wait_for("results service ready")
    holed = line.station("sim-01", 1)
    other = line.station("sim-02", 2)
    codes = line.wait_stations()
    line.close()
    outcome = record(line.account("sample blocks dropped on the way (router downsampling)", others=["sim-02"],
                                  note="the blocks the router dropped are fetched from the station's retention"))
    assert codes == {"sim-01": 0, "sim-02": 0}, "\n".join(holed.lines[-20:] + other.lines[-20:])
    assert outcome.meets_target and outcome.expected == outcome.filed == 2, outcome
    assert any(re.search(r"run sim-01-\S+ of station sim-01: its station sent \d+ message", ln)
               for ln in solver.lines), "the holes were not asked of the station"
