"""The console in a real browser (Debian's chromium through Playwright) against the in-process line in serve
mode: real simulated stations, solver and results service, the console on its own bus session, logged in
through its login page (accounts of tests/console/conftest.py).

Not in ``make test`` (marked ``browser``): ``make test-browser`` runs them. Every wait is a Playwright
expectation with a generous timeout (the machine may be busy); screenshots of each page go to
build/screenshots/.
"""

from __future__ import annotations

import csv
import http.server
import io
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect, sync_playwright

from linecal.console.config import ConsoleConfig
from linecal.console.server import Console
from linecal.inprocess import InProcessLine
from shared.bus import BusConfig
from shared.wire.commands import AbortCommand, StartCommand
from tests.conftest import free_endpoint
from tests.console.conftest import USERS, make_accounts

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync"]
SHOTS = Path(__file__).resolve().parents[2] / "build" / "screenshots"
#: Simulated seconds per real second: fast for the batch that must PASS, slow where a run must still be
#: running when the test acts on it (abort, a station closed mid-run).
FAST, SLOW = 40.0, 2.0
STATIONS = {"gimbal-01": FAST, "gimbal-02": SLOW, "gimbal-03": FAST, "gimbal-04": SLOW, "gimbal-05": SLOW}
LONG_MS = 120_000  # a run and its fit on a busy machine


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[InProcessLine, str]]:
    out = tmp_path_factory.mktemp("console-line") / "results"
    line = InProcessLine(out, serve=True, plots=True, endpoint=free_endpoint())
    console: Console | None = None
    try:
        # the console first: a station publishes its idle state once, when it starts taking commands
        console = Console(ConsoleConfig(line=line.line, port=0, bus=BusConfig(connect=[line.endpoint]),
                                        results_dir=out, stations=list(STATIONS)), make_accounts())
        url = console.start()
        for i, (sid, scale) in enumerate(STATIONS.items()):
            line.add_station(sid, slots=2, time_scale=scale, seed=100 + i)
        yield line, url
    finally:
        if console is not None:
            console.close()
        line.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    assert CHROMIUM.is_file(), f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium)"
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def log_in(page: Any, url: str, user: str, password: str | None = None) -> None:
    """Through the login form, as an operator does: the console's own page, the account's password."""
    page.goto(f"{url}login")
    page.locator('[data-field="user"]').fill(user)
    page.locator('[data-field="password"]').fill(password if password is not None else USERS[user][1])
    page.locator('[data-role="login-submit"]').click()


@pytest.fixture
def anonymous(browser: Any, served: tuple[InProcessLine, str]) -> Iterator[Any]:
    """A page of a browser that has not logged in; it fails the test on a script error, a request for what is not
    there, or anything the pages do that their Content-Security-Policy refuses."""
    context = browser.new_context(viewport={"width": 1500, "height": 950}, accept_downloads=True)
    pg = context.new_page()
    errors: list[str] = []
    missing: list[str] = []
    refused: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.on("response", lambda r: missing.append(r.url) if r.status == 404 else None)
    _, url = served
    # the console's own pages only: a framing page of another site is refused by the console's policy on purpose
    pg.on("console", lambda m: refused.append(m.text) if "Content Security Policy" in m.text
          and pg.url.startswith(url) else None)
    yield pg
    context.close()
    assert errors == [], f"the page raised: {errors}"
    assert missing == [], f"the pages asked for what is not there (a favicon?): {missing}"
    assert refused == [], f"the console's own pages broke its Content-Security-Policy: {refused}"


@pytest.fixture
def page(anonymous: Any, served: tuple[InProcessLine, str]) -> Any:
    """A page logged in as an engineer (who may do everything the tests do)."""
    _, url = served
    log_in(anonymous, url, "emil")
    expect(anonymous.locator('[data-role="who"]')).to_have_text("emil (engineer)", timeout=30_000)
    return anonymous


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def near(angle_deg: int) -> re.Pattern[str]:
    """The page's text of an angle within 0.5 deg of ``angle_deg`` (one decimal)."""
    tenths = range(angle_deg * 10 - 4, angle_deg * 10 + 5)
    return re.compile("^(" + "|".join(re.escape(f"{t / 10:.1f}") for t in tenths) + ")°$")


def card(page: Any, sid: str) -> Any:
    return page.locator(f'[data-station="{sid}"]')


def scan(page: Any, sid: str, *serials: str) -> None:
    """Type each serial and Enter into the first slot, as a barcode scanner does: focus moves on."""
    inputs = card(page, sid).locator("input[data-slot]")
    for i in range(inputs.count()):
        inputs.nth(i).fill("")
    inputs.first.click()
    for serial in serials:
        page.keyboard.type(serial)
        page.keyboard.press("Enter")


def test_a_batch_scanned_in_passes_and_is_on_file(page: Any, served: tuple[InProcessLine, str]) -> None:
    _, url = served
    page.goto(url)
    c = card(page, "gimbal-01")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    expect(page.locator('[data-service="solver"]')).to_have_text("solver: UP", timeout=30_000)
    expect(page.locator('[data-service="results"]')).to_have_text("results: UP", timeout=30_000)
    scan(page, "gimbal-01", "BR-0001", "BR-0002")
    expect(c.locator('input[data-slot="0"]')).to_have_value("BR-0001")
    expect(c.locator('input[data-slot="1"]')).to_have_value("BR-0002")
    start = c.locator('[data-role="start"]')
    expect(start).to_be_enabled(timeout=30_000)
    expect(start).to_be_focused(timeout=30_000)  # after the last slot's Enter: one more Enter starts
    page.keyboard.press("Enter")
    expect(c.locator('[data-role="reply"]')).to_have_text("started", timeout=30_000)
    expect(c.locator('[data-slot="0"] .serial')).to_have_text("BR-0001", timeout=30_000)
    expect(c.locator('[data-role="run"]')).to_contain_text("running", timeout=30_000)
    shot(page, "line-running")
    for slot in ("0", "1"):
        expect(c.locator(f'.slot[data-slot="{slot}"] [data-verdict]')).to_have_text("PASS", timeout=LONG_MS)
    shot(page, "line")

    # the unit's page, with its plots once the results service has drawn them
    page.goto(f"{url}unit/BR-0001")
    expect(page.locator("h2")).to_contain_text("BR-0001", timeout=30_000)
    expect(page.locator("h2 [data-verdict]")).to_have_text("PASS")
    expect(page.locator('[data-check="rotation_angle_x"]')).to_contain_text("PASS")
    # the calibration written into the unit and read back at the verification poses
    verification = page.locator('[data-role="verification"]')
    expect(verification).to_contain_text("read from the unit after the write")
    expect(verification.locator("tr[data-pose]")).to_have_count(4)
    expect(page.locator('[data-check="verify_accel_magnitude"]')).to_contain_text("PASS")
    page.wait_for_function("""() => { const i = document.querySelector('img[data-plot="accel.png"]');
                                      return i !== null && i.complete && i.naturalWidth > 0; }""", timeout=LONG_MS)
    expect(page.locator('[data-file="calibration.json"]')).to_be_visible()
    # the firmware export, the same text as `linecal results export --format c-header`
    href = page.locator('[data-export="c-header"]').get_attribute("href") or ""
    header = page.request.get(url + href.lstrip("/"), fail_on_status_code=True)
    assert "BR-0001" in header.text() and "float gain[3][3]" in header.text()
    shot(page, "unit")
    # narrow: the tables overflow rather than break a number ("1.05e-" then "6") over two lines
    page.set_viewport_size({"width": 640, "height": 950})
    expect(page.locator('[data-sensor="gyro"] tr[data-role="units"]')).to_contain_text("counts")
    broken = page.evaluate("""() => [...document.querySelectorAll('td.num')].filter((td) => {
        const r = document.createRange(); r.selectNodeContents(td); return r.getClientRects().length > 1;
      }).map((td) => td.textContent)""")
    assert page.locator("td.num").count() > 20 and broken == [], f"numbers wrapped: {broken}"
    shot(page, "unit-narrow")
    page.set_viewport_size({"width": 1500, "height": 950})

    # found in the results search, and exported
    page.goto(f"{url}results")
    page.locator('[data-filter="serial"]').fill("BR-000")
    page.locator('form.filters button[type="submit"]').click()
    expect(page.locator('[data-role="rows"] tr[data-serial]')).to_have_count(2, timeout=30_000)
    expect(page.locator('[data-role="rows"] tr[data-serial="BR-0002"]')).to_contain_text("PASS")
    shot(page, "results")
    with page.expect_download(timeout=30_000) as dl:
        page.locator('[data-role="csv"]').click()
    text = Path(dl.value.path()).read_text(encoding="utf-8")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert sorted(r["unit_serial"] for r in rows) == ["BR-0001", "BR-0002"]
    assert {r["verdict"] for r in rows} == {"PASS"} and {r["station"] for r in rows} == {"gimbal-01"}

    # scanned again: flagged as a retest
    page.goto(url)
    scan(page, "gimbal-01", "BR-0001")
    expect(card(page, "gimbal-01").locator('[data-role="slot-msg"][data-slot="0"]')).to_contain_text(
        "retest", timeout=30_000)


def test_an_invalid_serial_is_shown_inline_and_nothing_moves(page: Any, served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page.goto(url)
    c = card(page, "gimbal-03")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    scan(page, "gimbal-03", "BAD SERIAL/1", "OK-1")
    msg = c.locator('[data-role="slot-msg"][data-slot="0"]')
    expect(msg).to_contain_text("is not a valid unit serial", timeout=30_000)
    expect(c.locator('input[data-slot="0"]')).to_have_attribute("aria-invalid", "true")
    expect(c.locator('[data-role="start"]')).to_be_disabled()
    c.locator('[data-role="start"]').click(force=True)  # a click on the disabled button sends nothing
    shot(page, "line-invalid-serial")
    scan(page, "gimbal-03", "OK-1", "OK-1")
    expect(c.locator('[data-role="slot-msg"][data-slot="1"]')).to_contain_text("already in slot 0", timeout=30_000)
    expect(c.locator('[data-role="start"]')).to_be_disabled()
    expect(c.locator('[data-role="run"]')).to_have_attribute("data-status", "idle")
    assert line.commands["gimbal-03"].outcomes.empty()


def test_abort_a_running_batch(page: Any, served: tuple[InProcessLine, str]) -> None:
    _, url = served
    page.goto(url)
    c = card(page, "gimbal-02")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    scan(page, "gimbal-02", "AB-0001", "")
    expect(c.locator('[data-role="start"]')).to_be_enabled(timeout=30_000)
    c.locator('[data-role="start"]').click()
    expect(c.locator('[data-role="run"]')).to_have_attribute("data-status", "running", timeout=30_000)
    abort = c.locator('[data-role="abort"]')
    expect(abort).to_be_enabled()
    abort.click()
    expect(c.locator('.slot[data-slot="0"] [data-verdict]')).to_have_text("ABORTED", timeout=LONG_MS)
    expect(c.locator('[data-role="run"]')).to_contain_text("ABORTED")
    shot(page, "line-aborted")


def test_jog_an_idle_gimbal(page: Any, served: tuple[InProcessLine, str]) -> None:
    _, url = served
    page.goto(f"{url}station/gimbal-03")
    go = page.locator('[data-role="jog"]')
    expect(go).to_be_enabled(timeout=30_000)
    expect(page.locator('[data-axis="pan"]')).to_have_text("0.0°", timeout=30_000)
    page.locator('[data-field="pan"]').fill("30")
    page.locator('[data-field="tilt"]').fill("-20")
    go.click()
    expect(page.locator('[data-role="reply"]')).to_have_text("jog accepted", timeout=30_000)
    # the reported angles, within the servos' resolution of the targets
    expect(page.locator('[data-axis="pan"]')).to_have_text(near(30), timeout=LONG_MS)
    expect(page.locator('[data-axis="tilt"]')).to_have_text(near(-20), timeout=LONG_MS)
    page.locator('[data-jog="roll+10"]').click()
    expect(page.locator('[data-axis="roll"]')).to_have_text(near(10), timeout=LONG_MS)
    shot(page, "station")
    page.locator('[data-role="home"]').click()
    expect(page.locator('[data-role="reply"]')).to_have_text("home accepted", timeout=30_000)


def test_a_station_closed_mid_run_shows_as_gone_within_2_s(page: Any, served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page.goto(url)
    c = card(page, "gimbal-04")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    scan(page, "gimbal-04", "GO-0001", "GO-0002")
    expect(c.locator('[data-role="start"]')).to_be_enabled(timeout=30_000)
    c.locator('[data-role="start"]').click()
    expect(c.locator('[data-role="run"]')).to_have_attribute("data-status", "running", timeout=30_000)
    line.stations["gimbal-04"].close()
    expect(c.locator('[data-role="alive"]')).to_have_text("GONE", timeout=2_000)  # the requirement itself
    expect(c).to_have_class("card gone")
    expect(c.locator('[data-role="pose"]')).not_to_contain_text("moving")  # its last state is stale
    # the solver's verdict on the lost run, beside GONE, and the units to run again
    run = c.locator('[data-role="run"]')
    # a station closing may still get its abort out ("the station is stopping") or just vanish ("left the bus")
    expect(run).to_have_attribute("data-status", re.compile(r"^(failed|aborted)$"), timeout=LONG_MS)
    aborted = run.get_attribute("data-status") == "aborted"
    expect(run).to_contain_text("STATION GONE (not on the bus) · " + ("ABORTED: " if aborted else "run failed: "))
    for slot, serial in (("0", "GO-0001"), ("1", "GO-0002")):
        expect(c.locator(f'.slot[data-slot="{slot}"] .serial')).to_have_text(serial)
        expect(c.locator(f'.slot[data-slot="{slot}"] [data-verdict]')).to_have_text("ABORTED" if aborted else "ERROR")
    shot(page, "line-station-gone")


def test_a_batch_started_from_the_command_line_shows_its_serials(page: Any,
                                                                  served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page.goto(url)
    c = card(page, "gimbal-05")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    assert line.send("gimbal-05", StartCommand(serials={"0": "CMD-3A", "1": "CMD-3B"})).accepted
    expect(c.locator('[data-role="run"]')).to_have_attribute("data-status", "running", timeout=30_000)
    expect(c.locator('.slot[data-slot="0"] .serial')).to_have_text("CMD-3A", timeout=30_000)
    expect(c.locator('.slot[data-slot="1"] .serial')).to_have_text("CMD-3B")
    assert line.send("gimbal-05", AbortCommand(reason="operator")).accepted
    for slot, serial in (("0", "CMD-3A"), ("1", "CMD-3B")):
        expect(c.locator(f'.slot[data-slot="{slot}"] [data-verdict]')).to_have_text("ABORTED", timeout=LONG_MS)
        expect(c.locator(f'.slot[data-slot="{slot}"] .serial')).to_have_text(serial)
    shot(page, "line-command-aborted")


def test_start_follows_the_fields_as_typed(page: Any, served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page.goto(url)
    c = card(page, "gimbal-03")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    start = c.locator('[data-role="start"]')
    c.locator('input[data-slot="0"]').click()
    page.keyboard.type("TY-0001")  # no Enter, no blur
    expect(start).to_be_enabled(timeout=30_000)
    expect(c.locator('input[data-slot="0"]')).to_be_focused()
    c.locator('input[data-slot="1"]').click()
    page.keyboard.type("TY-0001")  # a duplicate, the focus still in its field
    expect(c.locator('[data-role="slot-msg"][data-slot="1"]')).to_contain_text("already in slot 0", timeout=30_000)
    expect(start).to_be_disabled()
    page.keyboard.press("Backspace")  # TY-000: valid again
    expect(start).to_be_enabled(timeout=30_000)
    expect(c.locator('[data-role="slot-msg"][data-slot="1"]')).to_have_text("")
    page.keyboard.type("1 x")  # "TY-0001 x": not a serial
    expect(start).to_be_disabled(timeout=30_000)
    expect(c.locator('[data-role="slot-msg"][data-slot="1"]')).to_contain_text("not a valid unit serial",
                                                                               timeout=30_000)
    assert line.commands["gimbal-03"].outcomes.empty()


def test_the_login_page_lets_in_whoever_gives_a_password_and_logout_ends_it(
        anonymous: Any, served: tuple[InProcessLine, str]) -> None:
    _, url = served
    page = anonymous
    page.goto(f"{url}results?verdict=PASS")
    expect(page).to_have_url(re.compile(r"/login\?next="), timeout=30_000)  # no session: the login page
    expect(page.locator('[data-role="login"]')).to_be_visible()
    shot(page, "login")
    page.locator('[data-field="user"]').fill("olga")
    page.locator('[data-field="password"]').fill("not-her-password")
    page.locator('[data-role="login-submit"]').click()
    expect(page.locator('[data-role="login-message"]')).to_have_text("Wrong user name or password.", timeout=30_000)
    expect(page.locator('[data-field="user"]')).to_have_value("olga")  # kept; the password is not
    assert page.context.cookies() == []
    page.locator('[data-field="password"]').fill(USERS["olga"][1])
    page.locator('[data-role="login-submit"]').click()
    expect(page).to_have_url(f"{url}results?verdict=PASS", timeout=30_000)  # back where it was going
    expect(page.locator('[data-role="who"]')).to_have_text("olga (operator)")
    expect(page.locator('[data-nav="audit"]')).to_be_hidden()  # an operator does not read the trail
    [cookie] = page.context.cookies()
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and len(cookie["value"]) >= 40
    assert page.evaluate("document.cookie") == ""  # no script of any page can read the session
    page.locator('[data-role="logout"]').click()
    expect(page).to_have_url(f"{url}login", timeout=30_000)
    page.goto(url)
    expect(page).to_have_url(re.compile(r"/login\?next="), timeout=30_000)  # the session is gone


def test_a_viewer_sees_the_line_but_cannot_start_or_move_anything(
        anonymous: Any, served: tuple[InProcessLine, str]) -> None:
    line, url = served
    page = anonymous
    log_in(page, url, "vera")
    expect(page.locator('[data-role="who"]')).to_have_text("vera (viewer)", timeout=30_000)
    c = card(page, "gimbal-03")
    expect(c.locator('[data-role="alive"]')).to_have_text("ALIVE", timeout=30_000)
    scan(page, "gimbal-03", "VW-0001", "VW-0002")
    expect(c.locator('[data-role="slot-msg"][data-slot="0"]')).to_have_text("", timeout=30_000)
    expect(c.locator('[data-role="start"]')).to_be_disabled()
    # the server says no as well, whatever a page sends
    r = page.request.post(f"{url}api/station/gimbal-03/command", data={"command": "home"},
                          headers={"X-Linecal-Console": "1"})
    assert r.status == 403 and "viewer" in r.json()["error"]
    page.goto(f"{url}station/gimbal-03")
    expect(page.locator('[data-role="status"]')).to_contain_text("only an engineer", timeout=30_000)
    expect(page.locator('[data-role="home"]')).to_be_disabled()
    expect(page.locator('[data-role="jog"]')).to_be_disabled()
    assert line.commands["gimbal-03"].outcomes.empty()


def test_another_site_cannot_frame_the_console(anonymous: Any, served: tuple[InProcessLine, str]) -> None:
    _, url = served
    page = anonymous
    # a page of another site (another origin on this machine, so that no rule of the browser about local
    # addresses stands in for the console's own), which puts the console in a frame to make a click on it
    # look like its own
    body = f'<h1>win a prize</h1><iframe id="console" src="{url}login"></iframe>'.encode()

    class Other(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Other)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    try:
        with page.expect_event("framenavigated", predicate=lambda f: f.parent_frame is not None,
                               timeout=30_000) as nav:
            page.goto(f"http://localhost:{other.server_port}/")
        # the browser refused to show the console in the frame: its error page stands there instead
        assert nav.value.url.startswith("chrome-error://"), nav.value.url
    finally:
        other.shutdown()
        other.server_close()
    expect(page.frame_locator("#console").locator('[data-role="login"]')).to_have_count(0)
    expect(page.locator("h1")).to_have_text("win a prize")
