"""A gimbal whose servo wears run by run is flagged on the line page by its control charts before any of its units
fails: the in-process line in serve mode with one simulated station whose roll servo turns a little further every
run (the simulator's ``servo-wear``), the console on its own bus session, Debian's chromium through Playwright.

Not in ``make test`` (marked ``browser``): ``make test-browser`` runs it. Every wait is a Playwright expectation
or a queue's with a timeout; screenshots go to build/screenshots/.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from playwright.sync_api import expect

from linecal.console.config import ConsoleConfig, ControlCharts
from linecal.console.control import RULES
from linecal.console.server import Console
from linecal.inprocess import InProcessLine
from services.results.store import ResultStore
from shared.bus import BusConfig
from shared.wire.commands import StartCommand
from stations.sim.faults import ServoWear
from tests.conftest import free_endpoint
from tests.console.conftest import make_accounts
from tests.console.test_browser import FAST, LONG_MS, anonymous, browser, card, page, shot

__all__ = ["anonymous", "browser", "page"]  # the fixtures of test_browser.py, on this module's line
pytestmark = pytest.mark.browser

WORN = "gimbal-06"
#: The wearing gimbal's baseline: the shipped 50 runs would take many minutes here; 8 set coarse limits, but the
#: wear is no subtle shift.
BASELINE_RUNS = 8
#: 0.05 deg more per 180 deg turned, every run from the first: its x and z rotations (the roll servo's) fail their
#: check (1 deg and the measurement's margin) from about the 17th run on this seed.
WEAR_DEG = 0.05
#: Runs the test waits for the flag at most: the first run judged is the 9th.
MAX_RUNS = 13
#: A rule named as the pages name it: its number, then its words.
ANY_RULE = "|".join(re.escape(f"rule {n} ({name}") for n, name in RULES.items())


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[InProcessLine, str]]:
    out = tmp_path_factory.mktemp("console-control") / "results"
    line = InProcessLine(out, serve=True, plots=False, endpoint=free_endpoint())
    console: Console | None = None
    try:
        console = Console(ConsoleConfig(line=line.line, port=0, bus=BusConfig(connect=[line.endpoint]),
                                        results_dir=out, stations=[WORN],
                                        control=ControlCharts(baseline_runs=BASELINE_RUNS)), make_accounts())
        url = console.start()
        line.add_station(WORN, slots=2, time_scale=FAST, seed=105,
                         faults=[ServoWear(gimbal_axis="roll", turn_error_per_run_deg=WEAR_DEG)])
        yield line, url
    finally:
        if console is not None:
            console.close()
        line.close()


def verdicts_on_file(line: InProcessLine) -> list[str]:
    with ResultStore(line.out, create=False) as store:
        return [r.verdict for r in store.list() if r.station == WORN]


def test_a_wearing_gimbal_is_flagged_by_a_western_electric_rule_while_all_its_units_pass(
        page: Any, served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page.goto(url)
    c = card(page, WORN)
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    status = c.locator('[data-role="run"]')
    flag = c.locator('[data-role="control"]')
    flagged_at = None
    for run in range(MAX_RUNS):
        reply = line.send(WORN, StartCommand(serials={"0": f"WR-{run:03d}-0", "1": f"WR-{run:03d}-1"}))
        assert reply.accepted, reply.reason
        expect(status).to_contain_text(f"run {reply.run_id}", timeout=30_000)
        expect(status).to_have_attribute("data-status", re.compile(r"^(done|failed)$"), timeout=LONG_MS)
        for slot in ("0", "1"):
            expect(c.locator(f'.slot[data-slot="{slot}"] [data-verdict]')).to_have_text("PASS")
        assert verdicts_on_file(line) == ["PASS"] * 2 * (run + 1)  # every unit of the gimbal filed so far
        expect(c).to_have_attribute("data-control-runs", str(run + 1), timeout=30_000)  # judged with this run
        if flag.is_visible():
            flagged_at = run
            break
    assert flagged_at is not None, f"{WORN} was not flagged in {MAX_RUNS} runs while its servo wore"
    assert flagged_at >= BASELINE_RUNS  # nothing is judged before the baseline is on file
    # the roll servo turns the x rotation: its chart names the rule that fired
    expect(flag.locator('.flag[data-check="gyro.rotation_angle_x"]')).to_contain_text(
        re.compile(rf"rotation angle error, x .*Western Electric ({ANY_RULE})"))
    shot(page, "line-control-flag")

    c.locator('[data-role="charts"]').click()
    expect(page).to_have_url(f"{url}charts?station={WORN}", timeout=30_000)
    chart = page.locator('figure[data-check="gyro.rotation_angle_x"]')
    expect(chart.locator("circle.point")).to_have_count(flagged_at + 1, timeout=30_000)
    expect(chart.locator("circle.point.base")).to_have_count(BASELINE_RUNS)
    expect(chart.locator("circle.point.signal").last).to_have_attribute("data-rules", re.compile(r"^[1-4]( [1-4])*$"))
    expect(chart.locator('[data-role="signals"] li').first).to_contain_text(re.compile(ANY_RULE))  # the latest
    expect(page.locator('[data-role="yield-station"] rect.yield-bar').first).to_be_visible()
    shot(page, "charts-station")
    page.goto(f"{url}charts")
    bars = page.locator('[data-role="yield-line"] rect.yield-bar')
    expect(bars.first).to_be_visible(timeout=30_000)
    # every unit filed is in the line's hours (one or two of them: the runs may cross an hour)
    total = bars.evaluate_all("bars => bars.reduce((n, b) => n + Number(b.getAttribute('data-total')), 0)")
    assert total == 2 * (flagged_at + 1)
    shot(page, "charts")
