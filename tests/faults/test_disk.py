"""The results directory fails under the running line: a full disk (a small tmpfs as the results directory)
and a directory turned read-only. The solver keeps every record until the results service acknowledges it."""

from __future__ import annotations

from collections.abc import Callable

from tests.faults.line import Line, Outcome
from tests.faults.mounts import fill, make_read_only, make_writable, tmpfs

Record = Callable[[Outcome], Outcome]
#: The results directory's disk: the index and a few units (one unit's record, datasets and plots: ~0.5 MiB).
DISK_BYTES = 8 * 1024 * 1024
UNITS = [f"SIM-{name}-000-{slot}" for name in ("sim-01", "sim-02") for slot in (0, 1)]


def test_a_full_results_disk_then_space_freed(line: Line, record: Record) -> None:
    with tmpfs(line.out, DISK_BYTES) as disk:
        line.start_server()
        filled = fill(disk)  # full before the first record comes
        stations = line.two_stations(started=False)
        assert line.results is not None
        line.results.wait_for("No space left on device", timeout_s=240)
        for st in stations:
            st.wait_for(r"run \S+ completed", timeout_s=240)
        assert line.results.p.poll() is None  # space may come back: it keeps running
        filled.unlink()
        for unit in UNITS:
            line.results.wait_for(rf"stored {unit} ", timeout_s=120)
        codes = line.wait_stations()
        line.close()
        outcome = record(line.account("results disk full (tmpfs), then freed", others=["sim-01", "sim-02"],
                                      note="records wait in the solver until space is freed"))
    assert codes == {"sim-01": 0, "sim-02": 0}
    assert outcome.meets_target and outcome.filed == outcome.expected == 2, outcome


def test_a_results_directory_turned_read_only(line: Line, record: Record) -> None:
    with tmpfs(line.out, 64 * DISK_BYTES):
        line.start_server()
        line.two_stations()
        make_read_only(line.out)
        results = line.results
        assert results is not None
        # the first record it cannot write ends it, non-zero, saying why (a service manager restarts it)
        assert results.exit_code(240) == 1, "\n".join(results.lines[-20:])
        results.wait_for("cannot go on: .*Read-only file system")
        refused = line.restart(results)  # restarted while still read-only: one line, exit 2
        assert refused.exit_code(60) == 2
        assert any("is not writable" in ln for ln in refused.lines), refused.lines
        make_writable(line.out)
        again = line.restart(refused)
        for unit in UNITS:
            again.wait_for(rf"stored {unit} ", timeout_s=120)
        codes = line.wait_stations()
        line.close()
        outcome = record(line.account("results directory read-only, then writable", others=["sim-01", "sim-02"],
                                      note="the service exits 1 and refuses to start (exit 2) until writable"))
    assert codes == {"sim-01": 0, "sim-02": 0}
    assert outcome.meets_target and outcome.filed == outcome.expected == 2, outcome
