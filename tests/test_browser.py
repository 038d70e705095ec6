"""The technician's UI in a real browser: Playwright driving Debian's Chromium against `mfns serve`.

The device panel, an abort, a viewer who sees no start or jog button, a wrong token that shows the
server's own message, a scheduler's queue. A screenshot of each step is kept in
tests/artifacts/screenshots/. The helpers here drive a whole calibration from the UI alone (log in,
start a run, answer every operator step with the Simulator panel as the technician's hands, watch
the capture, read the results with their plots); tests/test_browser_dirty.py runs that whole
calibration once, from a station left dirty, so the suite pays for one UI calibration, not two.

Timeouts are safety nets for a hung service, never assertions about speed.
"""

from __future__ import annotations

import re

import pytest

import playwright.sync_api as playwright_sync
from browser_helpers import SCREENSHOTS, TOKENS, chromium, new_page, running_service

pytestmark = pytest.mark.xdist_group("test_browser")  # one service and one Chromium for the module, with --dist loadgroup

expect = playwright_sync.expect


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with running_service(tmp_path_factory.mktemp("browser-service")) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser, service):
    with new_page(browser, service.url) as pg:
        yield pg


class Shots:
    def __init__(self, name: str) -> None:
        self.folder = SCREENSHOTS / name
        self.folder.mkdir(parents=True, exist_ok=True)
        for old in self.folder.glob("*.png"):
            old.unlink()
        self.n = 0
        self.taken: list[str] = []

    def __call__(self, page, what: str, full_page: bool = False) -> None:
        self.n += 1
        name = f"{self.n:02d}-{what}.png"
        page.screenshot(path=str(self.folder / name), full_page=full_page)
        self.taken.append(what)


def log_in(page, token: str) -> None:
    page.goto("/")
    page.fill("#token", token)
    page.click("#login")


# --- driving the wizard ------------------------------------------------------------------------

def sim_then_confirm(page, sim_button: str) -> None:
    """Do what the Simulator panel offers (the technician's hands), then confirm the prompt."""
    page.click(sim_button)
    expect(page.locator("#sim-done")).to_contain_text("Done")
    page.click("#confirm")


def settled_box(page, selector: str, tries: int = 50):
    """The element's bounding box; the live guidance re-renders it every 0.3 s, and a box asked for
    while it is being replaced is None, so ask again (bounded: ``tries`` x 0.1 s)."""
    for _ in range(tries):
        expect(page.locator(selector)).to_be_visible()
        box = page.locator(selector).bounding_box()
        if box is not None:
            return box
        page.wait_for_timeout(100)
    return None


def watch(page, step: str, shots, seen: set) -> None:
    """Screenshots of the steps that need no answer, while they run."""
    if step == "turntable_capture" and step not in seen:
        text = page.locator("#progress-text")
        expect(text).to_contain_text(re.compile(r"^([4-9]|\d\d) of \d+"))
        expect(text).to_contain_text("left")  # the time left
        expect(page.locator("#dials svg.dial .mark.needle")).to_have_count(2)
        expect(page.locator("#dials svg.dial .mark.target")).to_have_count(2)
        shots(page, "turntable-capture")
        seen.add(step)
        page.click("#pause")  # pause is at hand during the capture, and the run goes on after a resume
        expect(page.locator("#run-state .badge")).to_have_text("paused")
        expect(page.locator('.step[data-step="turntable_capture"]')).to_have_attribute("data-state", "paused")
        expect(page.locator("#screen-state .badge")).to_have_text("paused")  # the list and the screen agree
        message = page.locator("#state-message").inner_text()
        assert "turntable_capture" not in message and "Turntable capture" in message, message
        expect(text).to_contain_text("held while paused")  # the step's time left stands still
        held = page.locator("#run-progress-text").inner_text()
        page.wait_for_timeout(2500)  # two ticks of the countdown: nothing moves while paused
        assert page.locator("#run-progress-text").inner_text() == held
        shots(page, "turntable-capture-paused")
        page.click("#resume")
        expect(page.locator("#run-state .badge")).to_have_text("running")
    elif step in ("solve", "verify") and step not in seen:
        shots(page, step)
        seen.add(step)


# --- the tests ---------------------------------------------------------------------------------------

def check_the_finished_run_screens(page, shots) -> None:
    """After a whole run ended done: the report, every step's screen, the results with their plots,
    the schedule and the device panel, each as the technician reads it."""
    expect(page.locator("#report-table tbody tr")).to_have_count(3)
    for cid in ("x", "y", "z"):  # every export, the OpenCV files included
        expect(page.locator(f'#downloads li[data-file="camera-{cid}.yml"] button')).to_be_visible()
    expect(page.locator("#run-progress-text")).to_contain_text("100 % of the run")
    shots(page, "report")
    for n, step in enumerate(("preparation", "levelling", "laser_alignment", "free_frames", "turntable_capture", "solve",
                              "verify", "report"), start=1):
        page.click(f'.step[data-step="{step}"]')  # the finished steps stay readable, numbered as in the list
        expect(page.locator(f'.screen-inner[data-step="{step}"]')).to_be_visible()
        expect(page.locator(f'.step[data-step="{step}"] .step-n')).to_have_text(str(n))
        expect(page.locator("#screen-title")).to_contain_text(f"{n}. ")
        expect(page.locator(f'.step[data-step="{step}"]')).to_have_attribute("data-state", "done")
        expect(page.locator("#screen-state .badge")).to_have_text("done")
        if step == "turntable_capture":  # a finished capture says how many frames, never "1 of 1"
            expect(page.locator("#progress-text")).to_contain_text(re.compile(r"^(\d+) of \1 frames · complete"))
            assert not page.locator("#progress-text").inner_text().startswith("1 of 1")
    shots(page, "verify-after-the-run")

    page.click("#results-link")
    rows = page.locator("#result-table tbody tr")
    expect(rows).to_have_count(3)
    for i in range(3):
        cells = rows.nth(i).locator("td")
        assert re.search(r"\d", cells.nth(0).inner_text()), rows.nth(i).inner_text()  # σ about the body axes leads
        for k in (1, 2, 3, 4):  # Euler angles, position, fx fy, cx cy: each with its 1σ
            assert cells.nth(k).inner_text().count("±") >= 2, rows.nth(i).inner_text()
    assert sorted(rows.nth(i).get_attribute("data-camera") for i in range(3)) == ["x", "y", "z"]
    expect(page.locator("#compare table")).to_have_count(3)  # method=paper beside method=joint
    # camera y's φ is 90.16°: its Euler σ is not the one to read, and the note says why
    expect(page.locator('#result-table tr[data-camera="y"]')).to_have_attribute("data-gimbal", "near")
    expect(page.locator("#gimbal-note")).to_contain_text("camera y")
    expect(page.locator("#compare-y tr.ill td").first).to_be_visible()
    # the residual plots show the fit's figures (the table's) or the re-prediction, each labelled
    fit_rms = {rows.nth(i).get_attribute("data-camera"): rows.nth(i).locator("td").nth(5).inner_text() for i in range(3)}
    per_camera = page.locator("#per-camera-values").inner_text()
    for cid, rms in fit_rms.items():
        assert f"{cid} {rms}" in per_camera, (fit_rms, per_camera)
    expect(page.locator("#plot-per-frame h4")).to_contain_text("fit residual")
    assert page.locator("#plot-per-frame svg .mark").count() >= 3 * 8
    expect(page.locator("#plot-per-camera svg .mark")).to_have_count(3)
    assert page.locator("#plot-vectors svg .mark").count() > 100
    expect(page.locator("#history svg")).to_have_count(3)
    assert page.locator("#history svg .mark").count() >= 3
    shots(page, "results", full_page=True)
    page.select_option("#residual-source", "predicted")
    expect(page.locator("#plot-per-frame h4")).to_contain_text("re-prediction from the recorded readings")
    expect(page.locator("#residual-explain")).to_contain_text("recorded turntable reading")
    page.select_option("#residual-source", "fit")
    page.select_option("#drift-param", "position_in_body_mm.2")
    page.select_option("#vec-camera", "z")
    assert page.locator("#plot-vectors svg .mark").count() > 100
    shots(page, "results-drift-and-vectors-of-z", full_page=True)

    page.click('#nav a[data-nav="schedule"]')
    expect(page.locator("section.card h3").first).to_be_visible()
    shots(page, "schedule")
    page.click('#nav a[data-nav="devices"]')
    expect(page.locator("#status-table")).to_contain_text("Main axis")
    expect(page.locator("#jog")).to_be_visible()
    shots(page, "devices")


def test_the_device_panel_says_what_it_did(page, service):
    """Home says "Homing…" at once and "Homed: …" with where the table ended; Stop during a slow jog
    says so at once and Move is offered again right after (no run is executing on this service)."""
    shots = Shots("devices")
    log_in(page, TOKENS["technician"])
    page.click('#nav a[data-nav="devices"]')
    expect(page.locator("#status-table")).to_contain_text("Main axis")
    page.click("#home")
    expect(page.locator("main .message.info")).to_contain_text("Homing both axes")  # said at once
    expect(page.locator("main .message.info")).to_have_text(re.compile(r"^Homed: main -?0\.00\d\d°, aux -?0\.00\d\d°\.$"))  # at home
    expect(page.locator("#jog")).to_be_enabled()
    shots(page, "homed")
    page.fill("#jog-main", "20")
    page.fill("#jog-aux", "0")
    page.fill("#jog-speed", "2")  # 10 s of travel: the Stop comes well within it
    page.click("#jog")
    expect(page.locator("#jog")).to_be_disabled()
    expect(page.locator("main .message.info")).to_contain_text("Moving to main 20.000°")
    page.wait_for_function("() => { const t = document.querySelector('#status-table'); return t && /Moving\\s*yes/.test(t.innerText); }")
    page.click("#stop")
    expect(page.locator("#jog")).to_be_enabled()  # Move is offered again right after Stop
    expect(page.locator("main .message.info")).to_have_text(re.compile(r"^Stopped\. The table is at main -?\d"))
    shots(page, "stopped")
    assert not page.errors, page.errors


def test_an_abort_shows_as_aborted(page, service):
    """Abort at the Preparation prompt: the run, the list and the step's screen all say aborted (not
    "failed"), no step is left "running", and the live views stop saying why (never "waiting" forever)."""
    shots = Shots("abort")
    log_in(page, TOKENS["technician"])
    page.click('#nav a[data-nav="new"]')
    page.fill("#note", "browser test: aborted at the preparation")
    page.click("#start-run")
    expect(page.locator('.prompt[data-step="preparation"]')).to_be_visible()
    expect(page.locator('figure.camera[data-loaded="true"]')).to_have_count(3)
    page.click("#abort")
    page.click("#abort-confirm")
    expect(page.locator("#run-state .badge")).to_have_text("aborted")
    expect(page.locator('.step[data-step="preparation"]')).to_have_attribute("data-state", "aborted")
    expect(page.locator('.step[data-step="preparation"] .step-state')).to_have_text("aborted")
    expect(page.locator("#screen-state .badge")).to_have_text("aborted")
    expect(page.locator("#step-ended")).to_contain_text("aborted")
    assert "failed" not in page.locator("#step-ended").inner_text()
    expect(page.locator('.step[data-state="running"]')).to_have_count(0)
    expect(page.locator('figure.camera[data-stopped="true"]')).to_have_count(3)  # each view says it stopped, and why
    expect(page.locator("figure.camera figcaption").first).to_contain_text("live view stopped: the run is aborted")
    expect(page.locator("#run-progress-text")).to_contain_text("aborted")
    shots(page, "aborted")
    page.reload()  # the same from the API's records alone
    expect(page.locator('.step[data-step="preparation"]')).to_have_attribute("data-state", "aborted")
    expect(page.locator("#screen-state .badge")).to_have_text("aborted")
    expect(page.locator(".live-ended")).to_be_visible()
    shots(page, "aborted-reloaded")
    assert not page.errors, page.errors


def test_a_quick_click_is_not_undone_by_the_page_before_it(page, service):
    """Devices, then Start a run before the Devices page has arrived (its script held back 2 s, as on a
    slow link): the run form stays on the screen when the late page arrives, and it works."""
    import threading

    released = threading.Event()

    def hold_devices(route):  # noqa: ANN001 - a playwright Route
        threading.Timer(2.0, released.set).start()
        released.wait(10)
        route.continue_()

    log_in(page, TOKENS["technician"])
    expect(page.locator("table.runs")).to_be_visible()
    page.route("**/js/devices.js*", hold_devices)
    page.click('#nav a[data-nav="devices"]')
    page.click('#nav a[data-nav="new"]')
    expect(page.locator("#note")).to_be_visible()
    released.wait(10)
    page.wait_for_timeout(1000)  # the held script has arrived and its route has ended by now
    expect(page.locator("#note")).to_be_visible()
    expect(page.locator("#status-table")).to_have_count(0)
    expect(page.locator("#nav a[aria-current=page]")).to_have_attribute("data-nav", "new")
    assert not page.errors, page.errors


def test_a_viewer_sees_no_start_or_jog_buttons(page, service):
    shots = Shots("viewer")
    log_in(page, TOKENS["viewer"])
    expect(page.locator("#who-name")).to_have_text("viewer (viewer)")
    expect(page.locator("table.runs")).to_be_visible()
    expect(page.locator("#new-run-link")).to_have_count(0)
    expect(page.locator('#nav a[data-nav="new"]')).to_be_hidden()
    shots(page, "runs")
    page.click('#nav a[data-nav="devices"]')
    expect(page.locator("#status-table")).to_be_visible()
    expect(page.locator("#no-controls")).to_be_visible()
    for control in ("#jog", "#home", "#stop", "#reset-fault"):
        expect(page.locator(control)).to_have_count(0)
    shots(page, "devices")
    status, runs = service.api("/api/runs", TOKENS["viewer"])
    if status == 200 and runs:
        page.goto(f"/#/run/{runs[0]['id']}")
        expect(page.locator("#screen .screen-inner")).to_be_visible()
        for control in ("#pause", "#resume", "#abort", "#confirm", "#sim-hold", "#stop-table"):
            expect(page.locator(control)).to_have_count(0)
        shots(page, "run")
    assert not page.errors, page.errors


def test_a_wrong_token_shows_the_servers_message(page, service):
    shots = Shots("login")
    status, body = service.api("/api/whoami", "not-a-token-of-this-service")
    assert status == 401
    log_in(page, "not-a-token-of-this-service")
    expect(page.locator(".login .message.error")).to_have_text(body["message"])
    expect(page.locator("#nav")).to_be_hidden()
    shots(page, "wrong-token")
    page.fill("#token", TOKENS["technician"])  # then the right one, from the keyboard
    expect(page.locator("#token")).to_be_focused()
    page.keyboard.press("Tab")
    expect(page.locator("#login")).to_be_focused()
    page.keyboard.press("Shift+Tab")
    page.keyboard.press("Enter")
    expect(page.locator("#who-name")).to_have_text("tech (technician)")
    shots(page, "logged-in")


def test_a_scheduler_reorders_the_queue(page, service):
    shots = Shots("schedule")
    created = []
    for n in range(3):  # the first executes (it waits at preparation), the others queue behind it
        status, run = service.api("/api/runs", TOKENS["technician"], {"config": {"note": f"queued {n}"}})
        assert status == 201, run
        created.append(run["id"])
    try:
        log_in(page, TOKENS["admin"])
        expect(page.locator("#who-name")).to_have_text("boss (admin)")
        page.click('#nav a[data-nav="schedule"]')
        rows = page.locator("section.card table tbody tr[data-run]")
        expect(rows).to_have_count(2)
        first, second = rows.nth(0).get_attribute("data-run"), rows.nth(1).get_attribute("data-run")
        shots(page, "queue")
        rows.nth(0).locator("button.down").click()
        expect(rows.nth(0)).to_have_attribute("data-run", second)
        expect(rows.nth(1)).to_have_attribute("data-run", first)
        station = service.api("/api/stations")[1][0]["name"]
        status, queue = service.api(f"/api/stations/{station}/queue")
        assert [r["id"] for r in queue] == [second, first]
        shots(page, "queue-reordered")
    finally:
        for run_id in reversed(created):
            service.api(f"/api/runs/{run_id}/abort", TOKENS["technician"], {}, "POST")
