"""Issue 12's "done when": a calibration through the UI alone from a dirty station, in Chromium.

The station is left as a careless earlier session would leave it: the table at main 30°, aux 10°,
a board held in front of camera x. Then the run meets the two traps a new technician falls into:
the accelerometer is not moved to the board at its first placement, and the free frames are
confirmed early, at 3 frames. The person recovers from each with what the UI itself says, and the
run ends with the simulator's true C_t^w within 0.05° of the identity about every axis (the board
levelled and aligned) and the levelling recorded at the zero pose. A screenshot of every step is
kept in tests/artifacts/screenshots/dirty-station/.

It is also the suite's one whole calibration from the UI: pause and resume during the capture,
the coverage view of the free frames, every step's screen after the run, the results with their
plots, the schedule and the device panel (test_browser.py's helpers).

Timeouts are safety nets for a hung service, never assertions about speed.
"""

from __future__ import annotations

import io
import json
import re
import time
import urllib.request
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import playwright.sync_api as playwright_sync
from browser_helpers import TOKENS, VIEWPORT, chromium, new_page, running_service
from test_browser import Shots, check_the_finished_run_screens, log_in, settled_box, sim_then_confirm, watch

pytestmark = pytest.mark.xdist_group("test_browser_dirty")  # one service and one Chromium for the module, with --dist loadgroup

expect = playwright_sync.expect
PlaywrightTimeout = playwright_sync.TimeoutError

RUN_SAFETY_S = 900
IDENTITY_TOLERANCE_DEG = 0.05
ZERO_POSE_TOLERANCE_DEG = 0.01


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with running_service(tmp_path_factory.mktemp("browser-dirty")) as s:
        yield s


@pytest.fixture(scope="module")
def page(service):
    with chromium() as browser, new_page(browser, service.url) as pg:
        yield pg


def make_dirty(service) -> str:
    """The station as an earlier session left it: table at (30°, 10°), a board held in front of camera x."""
    status, stations = service.api("/api/stations")
    assert status == 200, stations
    name = stations[0]["name"]
    status, out = service.api(f"/api/stations/{name}/home", TOKENS["technician"], {}, "POST")  # a fresh table has no reference yet
    assert status == 200, out
    status, out = service.api(f"/api/stations/{name}/jog", TOKENS["technician"], {"main_deg": 30.0, "aux_deg": 10.0}, "POST")
    assert status == 200, out
    assert abs(out["reached"]["main_deg"] - 30.0) < 0.01 and abs(out["reached"]["aux_deg"] - 10.0) < 0.01, out
    status, out = service.api(f"/api/stations/{name}/simulator", TOKENS["technician"], {"action": "hold_board", "camera": "x"}, "POST")
    assert status == 200, out
    return name


class Traps:
    """The two mistakes, each made once; what the UI said about each is kept for the asserts."""

    def __init__(self) -> None:
        self.accelerometer_left = False  # not moved at the first board placement
        self.accelerometer_told: str | None = None
        self.early_confirm_seen: dict | None = None
        self.coverage_seen: set[str] = set()  # cameras whose coverage view was checked


def prompt_of(page):
    card = page.locator(".prompt[data-seq]")
    return card.get_attribute("data-step"), card.get_attribute("data-kind"), card.get_attribute("data-seq")


def free_frames(page, service, run_id: str, shots, traps: Traps) -> None:
    hold = page.locator("#sim-hold")
    camera = re.search(r"camera (\S+)", hold.inner_text()).group(1)
    while True:
        count = page.locator(f'#free-count[data-camera="{camera}"]')
        expect(count).to_have_count(1)
        if count.get_attribute("data-done") == "true":
            break
        frames = int(count.get_attribute("data-frames") or 0)
        if frames == 3 and traps.early_confirm_seen is None:
            # the early confirm: the UI does not offer it, and says why; the API refuses it with the reason
            confirm = page.locator("#confirm")
            expect(confirm).to_be_disabled()
            why = page.locator("#confirm-why")
            expect(why).to_contain_text("at least 4")
            status, body = service.api(f"/api/runs/{run_id}/confirm", TOKENS["technician"], {"step": "free_frames", "inputs": {}}, "POST")
            traps.early_confirm_seen = {"ui": why.inner_text(), "status": status, "body": body}
            assert status == 422 and "at least 4" in body["message"], body
            page.evaluate("window.scrollTo(0, 0)")
            shots(page, f"free-frames-{camera}-early-confirm-refused")
            expect(page.locator(f'#free-count[data-camera="{camera}"]')).to_have_attribute("data-frames", "3")  # nothing lost
        if frames >= 3 and camera not in traps.coverage_seen:
            expect(page.locator("svg.coverage .mark").first).to_be_visible()
            expect(page.locator(f'figure.camera[data-camera="{camera}"][data-loaded="true"]')).to_have_count(1)
            expect(page.locator("#coverage-legend")).to_be_visible()
            expect(page.locator("#free-target")).to_contain_text("Target")
            page.evaluate("window.scrollTo(0, 0)")
            for what in ("#free-count", "#coverage-view svg"):  # count and coverage above the fold at 1366 x 768
                box = settled_box(page, what)
                assert box and box["y"] >= 0 and box["y"] + box["height"] <= VIEWPORT["height"], (what, box)
            shots(page, f"free-frames-{camera}-coverage")
            traps.coverage_seen.add(camera)
        hold.click()  # a new pose; the station takes a frame when the board is still and new
        try:  # a pose that gives no frame (not new enough) is replaced by another, as a person would
            page.wait_for_function(
                """([cam, n]) => { const e = document.querySelector('#free-count');
                     return e && e.dataset.camera === cam && (Number(e.dataset.frames) > n || e.dataset.done === 'true'); }""",
                arg=[camera, frames], timeout=5000)
        except PlaywrightTimeout:
            pass
    expect(page.locator("#free-frames-table tbody tr").first).to_be_visible()
    expect(page.locator("#confirm")).to_be_enabled()  # the target reached: the confirm is offered
    page.evaluate("window.scrollTo(0, 0)")
    shots(page, f"free-frames-{camera}")
    sim_then_confirm(page, "#sim-put-down")


def answer(page, service, run_id: str, shots, traps: Traps) -> None:
    step, kind, _ = prompt_of(page)
    text = page.locator("#prompt-text").inner_text()
    if step == "preparation":
        # every live view shows a frame or says why not (never "waiting for a frame…" for ever)
        page.wait_for_function("""() => { const f = [...document.querySelectorAll('figure.camera')];
            return f.length === 3 && f.every((e) => e.dataset.loaded === 'true' || e.dataset.error); }""")
        shots(page, "preparation")
        page.click("#confirm")
    elif kind == "place_accelerometer_turntable":
        shots(page, "levelling-accelerometer-on-turntable")
        sim_then_confirm(page, "#sim-accel-turntable")
    elif kind == "place_accelerometer_board" and not traps.accelerometer_left:
        traps.accelerometer_left = True  # the trap: confirmed with the accelerometer still on the turntable
        shots(page, "levelling-accelerometer-not-moved")
        page.click("#confirm")
    elif kind == "place_accelerometer_board":
        traps.accelerometer_told = text  # the UI's own guidance: it was not moved; place it on the board
        shots(page, "levelling-asked-again")
        sim_then_confirm(page, "#sim-accel-board")
    elif step == "levelling":
        expect(page.locator("svg.level .mark")).to_have_count(1)
        expect(page.locator("#tilt-table")).to_contain_text("Tilt about X")
        shots(page, "levelling-bubble")
        sim_then_confirm(page, "#sim-turn-board")
    elif step == "laser_alignment":
        expect(page.locator("svg.laser .mark.spot").first).to_be_visible()
        expect(page.locator("#laser-caption")).to_be_visible()
        expect(page.locator("#turn-direction")).to_contain_text("about Z")
        shots(page, "laser-alignment-trace")
        sim_then_confirm(page, "#sim-turn-board")
    elif step == "free_frames":
        free_frames(page, service, run_id, shots, traps)
    else:
        page.click("#confirm")


def drive(page, service, run_id: str, shots, traps: Traps) -> str:
    deadline = time.monotonic() + RUN_SAFETY_S
    seen: set[str] = set()
    while time.monotonic() < deadline:
        state = page.locator("#run-state .badge").inner_text().strip()
        if state in ("done", "failed", "aborted"):
            return state
        step = page.locator(".screen-inner").get_attribute("data-step")
        prompt = page.locator(f'.prompt[data-step="{step}"][data-seq]')
        if state == "waiting for operator" and prompt.count():
            seq = prompt.get_attribute("data-seq")
            answer(page, service, run_id, shots, traps)
            page.wait_for_selector(f'.prompt[data-seq="{seq}"]', state="detached")
        elif state == "paused" and page.locator("#redo").count():
            shots(page, f"{step}-redo-offered")  # a step that failed for want of data: redo it
            page.click("#redo")
            page.wait_for_selector("#redo", state="detached")
        else:  # the capture's dials, count and time left, pause and resume; solve and verify as they run
            watch(page, step, shots, seen)
            page.wait_for_timeout(200)
    raise AssertionError(f"the run did not end within {RUN_SAFETY_S} s (a hung service?)")


def run_truth(service, run_id: str) -> dict:
    req = urllib.request.Request(f"{service.url}/api/runs/{run_id}/folder.zip",
                                 headers={"Authorization": f"Bearer {TOKENS['technician']}"})
    with urllib.request.urlopen(req, timeout=60) as r:
        z = zipfile.ZipFile(io.BytesIO(r.read()))
    manifest = json.loads(z.read(f"{run_id}/dataset/manifest.json"))
    return manifest["truth"]


def test_a_calibration_from_a_dirty_station_through_the_ui(page, service):
    shots = Shots("dirty-station")
    make_dirty(service)
    log_in(page, TOKENS["technician"])
    expect(page.locator("#who-name")).to_have_text("tech (technician)")
    page.click('#nav a[data-nav="devices"]')
    # what the person finds: the table at 30°, 10°
    expect(page.locator("#status-table")).to_contain_text(re.compile(r"Main axis\s*(29\.99|30\.00)\d\d°"))
    expect(page.locator("#status-table")).to_contain_text(re.compile(r"Auxiliary axis\s*(9\.99|10\.00)\d\d°"))
    shots(page, "devices-dirty")

    page.click('#nav a[data-nav="new"]')
    page.fill("#frames", "8")
    page.fill("#note", "browser test: a dirty station, the traps, the recovery")
    page.click("#start-run")
    expect(page).to_have_url(re.compile(r"#/run/"))
    run_id = page.url.rsplit("/", 1)[-1]
    expect(page.locator("#pause")).to_be_visible()  # pause and abort at hand from the start
    expect(page.locator("#abort")).to_be_visible()
    traps = Traps()
    state = drive(page, service, run_id, shots, traps)
    assert state == "done", page.locator("#state-message").inner_text()
    check_the_finished_run_screens(page, shots)  # the report, every step's screen, the results, schedule, devices

    # each trap was met and the UI's own words led out of it
    assert traps.accelerometer_left and traps.accelerometer_told, traps.__dict__
    assert "not been moved" in traps.accelerometer_told, traps.accelerometer_told
    assert traps.early_confirm_seen is not None, "the free frames never stood at 3"

    # the levelling was measured at the zero pose, whatever the table's state before the run
    status, steps = service.api(f"/api/runs/{run_id}/steps")
    assert status == 200, steps
    levelling = next(s for s in steps if s["name"] == "levelling")
    assert levelling["state"] == "done", levelling
    for pose in (levelling["outputs"]["surface_pose_deg"], levelling["outputs"]["pose_deg"]):
        assert max(abs(a) for a in pose) <= ZERO_POSE_TOLERANCE_DEG, levelling["outputs"]

    # the simulator's true C_t^w at the capture: the board levelled and aligned with the turntable
    truth = run_truth(service, run_id)
    C = np.array(truth["turntable"]["rotation_tt_to_world"])
    about = np.degrees(Rotation.from_matrix(C).as_rotvec())
    assert np.all(np.abs(about) <= IDENTITY_TOLERANCE_DEG), about

    assert not page.errors, page.errors


def test_a_step_that_failed_for_want_of_data_is_redone_from_the_ui(page, service):
    """The laser knocked off the board: the laser step fails for want of spots, the run pauses and the
    step's screen says why with "Redo this step"; the laser put back, the redo completes the step
    and what came before (the preparation) is kept."""
    shots = Shots("redo")
    status, stations = service.api("/api/stations")
    name = stations[0]["name"]
    knock = [0.0, 10.0, 0.0]  # four turns of the laser's mount by 10° about Y_b: the spot leaves the board

    def turn_laser(sign: float) -> None:
        for _ in range(4):
            status, out = service.api(f"/api/stations/{name}/simulator", TOKENS["technician"],
                                      {"action": "turn_laser", "rotation_deg": [sign * v for v in knock]}, "POST")
            assert status == 200, out

    page.goto("/#/runs")
    if page.locator("#token").count():  # run alone: log in (after the test above the tab is logged in)
        log_in(page, TOKENS["technician"])
    page.click('#nav a[data-nav="new"]')
    page.check("#skip-levelling")  # the run is aborted after the laser step (skipping the solve is refused)
    page.fill("#note", "browser test: a failed laser step redone")
    page.click("#start-run")
    expect(page).to_have_url(re.compile(r"#/run/"))
    expect(page.locator('.prompt[data-step="preparation"]')).to_be_visible()
    turn_laser(+1)  # knocked while the station waits at the preparation
    page.click("#confirm")
    redo = page.locator("#redo")
    expect(redo).to_be_visible()
    expect(page.locator("#run-state .badge")).to_have_text("paused")
    expect(page.locator('.step[data-step="laser_alignment"]')).to_have_attribute("data-state", "failed")
    expect(page.locator("#screen-state .badge")).to_have_text("failed")  # the list and the screen agree
    expect(page.locator("#redo-reason")).to_contain_text("saw the laser spot on the board in")
    expect(page.locator('.step[data-step="preparation"]')).to_have_attribute("data-state", "done")
    expect(page.locator('.step[data-step="laser_alignment"] .step-n')).to_have_text("3")  # numbered as in the sequence, skips or not
    expect(page.locator("#screen-title")).to_have_text(re.compile(r"^3\. "))
    shots(page, "laser-failed-redo-offered")
    # the person puts the laser back (the simulator's hands), then redoes the step from the UI
    turn_laser(-1)
    redo.click()
    # the step ran again and swept: it asks for the board's turn, or is done if the board is aligned already
    laser = page.locator('.step[data-step="laser_alignment"]')
    expect(laser).to_have_attribute("data-state", re.compile("waiting|done"))
    expect(page.locator('.step[data-step="preparation"]')).to_have_attribute("data-state", "done")  # nothing lost
    if laser.get_attribute("data-state") == "waiting":  # (done: the screen has moved on to the next step)
        expect(page.locator("svg.laser .mark.spot").first).to_be_visible()
        shots(page, "laser-redone")
        page.click("#sim-turn-board")
        expect(page.locator("#sim-done")).to_contain_text("Done")
        page.click("#confirm")
    expect(laser).to_have_attribute("data-state", "done")
    page.click("#abort")
    page.click("#abort-confirm")
    expect(page.locator("#run-state .badge")).to_have_text(re.compile("aborted|done"))
    assert not page.errors, page.errors
