"""The shipped service files run on any machine with --state-dir: nothing is written under /var/lib."""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.conftest import free_port
from tests.deploy.procs import DEPLOY, PRODUCTS, Proc


def test_the_shipped_files_run_locally_with_a_state_dir(tmp_path: Path) -> None:
    d = tmp_path / "deploy"
    shutil.copytree(DEPLOY, d)
    shutil.copytree(PRODUCTS, tmp_path / "shared" / "products")  # beside it, as in a checkout
    port = str(free_port())
    for f in d.glob("*"):
        if f.suffix in (".toml", ".json5"):
            f.write_text(f.read_text().replace("7447", port))  # only the port: the state paths stay as shipped
    state = tmp_path / "state"
    procs: list[Proc] = []
    try:
        procs.append(Proc("router", "--config", str(d / "router.json5"), name="router"))
        procs[0].wait_for("router ready")
        results = Proc("results", "--config", str(d / "results.toml"), "--state-dir", str(state), name="results")
        solver = Proc("solver", "--config", str(d / "solver.toml"), "--state-dir", str(state), name="solver")
        procs += [results, solver]
        assert str(state / "results") in results.wait_for("results service ready")
        solver.wait_for("solver solver-1 ready")
        assert (state / "results" / "index.sqlite").exists() and (state / "solver-spool").is_dir()
    finally:
        codes = [p.stop() for p in reversed(procs)]
    assert codes == [0, 0, 0]
