"""Sample blocks dropped on the way: the router passes at most a few of one station's sample blocks a
second to the solver (Zenoh's downsampling, egress), while another station runs untouched. The run with
holes is filed complete: the solver asks the station's retention for exactly the blocks it lacks (query
replies are no puts: the downsampling does not touch them). Never filed from partial data."""

from __future__ import annotations

import re
from collections.abc import Callable

from tests.faults.line import Line, Outcome

Record = Callable[[Outcome], Outcome]


def test_sample_blocks_dropped_on_the_way(line: Line, record: Record) -> None:
    line.start_router(drop_samples_of=("sim-01",))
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
