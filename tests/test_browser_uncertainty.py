"""The uncertainty the solver computes, as the technician's UI shows it (Chromium under Playwright).

* The Report screen draws, per camera, covariance.json's projection uncertainty over the image
  beside the residual vectors (same frame and scale): every cell carries the file's 1σ, its
  colour maps back to that value through the colour bar, the valid-intrinsics region's outline
  follows the file's ``valid`` cells, and the median where the boards were is the file's.
* The run page of a hands-free capture shows the planner's predicted σ frame by frame from the
  ``predicted_sigma`` events: opened mid-run (the stored events replayed), live, and after its
  event stream drops (reopened after the last event it saw, the missed events replayed from the
  store); the badge always says what the last event says.

Cheap by design: one in-process service on the module's simulated station, one browser; the
runs are records seeded into the service's store (no CPC run executes): a solved folder of the
session's rendered paper capture, and a capture whose events are a real hands-free run's.
Timeouts are safety nets for a hung service, never assertions about speed.
"""

from __future__ import annotations

import ast
import fcntl
import hashlib
import json
import re
import shutil
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

import playwright.sync_api as playwright_sync
from browser_helpers import SCREENSHOTS, chromium, new_page
from service.residuals import CACHE, run_residuals
from service.settings import Role
from service_helpers import TOKENS, ServiceThread
from simulators.scene import load_scenario
from simulators.station import StationThread
from solver.dataset import load_dataset, to_json, write_atomic
from solver.pipeline import solve_dataset
from solver.uncertainty import write_covariance_beside

expect = playwright_sync.expect
pytestmark = pytest.mark.xdist_group("browser-uncertainty")  # one service and browser, with --dist loadgroup
ROOT = Path(__file__).resolve().parents[1]
SAFETY_MS = 60_000
NEVER = datetime(2999, 1, 1, tzinfo=timezone.utc)  # a queued run the worker must not start

# The predicted_sigma events of a real hands-free run of the simulated paper station (frame id,
# worst σ / target, which target), 45 frames, recorded from `mfns run ... --no-free-frames`
# through the service: the turntable alone does not meet the targets there (README, issue 17).
RECORDED = [
    ("z-tt-01", 3933.334443240431, "C_t_w.rotation_z"),
    *[(f"z-tt-{n:02d}", 3160.6192264482147, "y.rotation_body_y") for n in range(2, 17)],
    *[(f"y-tt-{n:02d}", 2969.495870195946, "x.rotation_body_x") for n in range(1, 17)],
    ("x-tt-01", 188.22307902617797, "x.r_bk_b_y"), ("x-tt-02", 63.1472767456077, "x.r_bk_b_x"),
    ("x-tt-03", 37.59164092984625, "x.r_bk_b_x"), ("x-tt-04", 27.131384700451964, "x.r_bk_b_x"),
    ("x-tt-05", 23.811133304217684, "x.r_bk_b_x"), ("x-tt-06", 21.109721519380567, "x.r_bk_b_x"),
    ("x-tt-07", 16.625390042494242, "x.r_bk_b_x"), ("x-tt-08", 13.737097621258913, "x.r_bk_b_x"),
    ("x-tt-09", 11.113969902677738, "x.r_bk_b_x"), ("x-tt-10", 8.91128038205356, "x.r_bk_b_x"),
    ("x-tt-11", 6.273660253028868, "x.r_bk_b_x"), ("x-tt-12", 5.562746392173833, "x.r_bk_b_x"),
    ("x-tt-13", 5.126009048303195, "x.r_bk_b_x"),
]
OPENED_AT, LIVE_UNTIL = 30, 33  # the page opens after 30 frames; 31-33 arrive live; 34-45 while it is away


def capture_events(n: int, fid: str, ratio: float, worst: str, total: int = len(RECORDED)) -> list[tuple[str, dict]]:
    """What the capture step emits for its n-th turntable frame (procedures/cpc.py), in its order."""
    cam = fid.split("-")[0]
    step = {"step": "turntable_capture"}
    return [("moving_to", {"frame_id": fid, "camera": cam, "main_deg": 0.0, "aux_deg": 0.0, **step}),
            ("frame_captured", {"frame_id": fid, "camera": cam, "kind": "turntable",
                                "reading_deg": {"main": 0.0, "aux": 0.0}, **step}),
            ("progress", {"done": n, "total": total, "message": f"{fid} at main 0.0000°, aux 0.0000°", **step}),
            ("predicted_sigma", {"frame_id": fid, "worst_ratio": ratio, "worst": worst, "target_met": ratio <= 1.0, **step})]


# --- fixtures ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser-uncertainty")
    with StationThread(load_scenario("paper").with_brisk_turntable(), 9) as station:
        with ServiceThread(root, [station.station_file()]) as svc:
            yield svc


def _solver_fingerprint() -> str:
    """Changes whenever what goes into a solved run folder changes: the solver, the residuals."""
    h = hashlib.sha256()
    for pattern in ("solver/*.py", "service/residuals.py", "procedures/guidance.py"):
        for p in sorted(ROOT.glob(pattern)):
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="module")
def solved_folder(rendered_capture, tmp_path_factory) -> Path:
    """The session's rendered paper capture solved as the CPC sequence leaves a run's folder
    (dataset/, result.json, covariance.json, the residuals' cache): once per test run, shared by
    the xdist workers the way rendered_capture is (a file lock; built aside, then renamed)."""
    capture = rendered_capture("paper", 1)
    shared = tmp_path_factory.getbasetemp().parent / f"solved-{capture.parent.name}-{_solver_fingerprint()}"
    with open(f"{shared}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not shared.is_dir():
            work = Path(f"{shared}.partial")
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir()
            (work / "dataset").symlink_to(capture, target_is_directory=True)
            dataset = load_dataset(work / "dataset")
            result = solve_dataset(dataset, "joint")
            write_atomic(work / "result.json", to_json(result))
            assert write_covariance_beside(work, result, {c.id: (c.width, c.height) for c in dataset.manifest.cameras})
            run_residuals(work)  # what the Report screen asks for, kept beside the result
            work.rename(shared)
    return shared


@pytest.fixture(scope="module")
def solved_run(service, solved_folder):
    """A finished run of the service's station whose folder is the solved capture."""
    run_id = finished_run(service.hub.store, next(iter(service.hub.workers)), solved_folder)
    return run_id, json.loads((solved_folder / "covariance.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def damaged_run(service, solved_folder):
    """The solved run's folder again with a damaged covariance.json: camera y's grid lost its last
    row, camera z's `valid` contradicts its threshold at one sample; camera x is intact."""
    source = solved_folder
    folder = service.settings.runs_root / "damaged"
    folder.mkdir(parents=True)
    (folder / "dataset").symlink_to((source / "dataset").resolve(), target_is_directory=True)
    for name in ("result.json", CACHE):  # the residuals' cache after the result it was computed from
        shutil.copy2(source / name, folder / name)
    cov = json.loads((source / "covariance.json").read_text(encoding="utf-8"))
    cov["projection_uncertainty"]["y"]["sigma_px"].pop()
    z = cov["projection_uncertainty"]["z"]
    r, c = np.argwhere(np.array(z["valid"]))[0]
    z["valid"][r][c] = False
    (folder / "covariance.json").write_text(json.dumps(cov), encoding="utf-8")
    return finished_run(service.hub.store, next(iter(service.hub.workers)), folder), cov


def finished_run(store, station: str, folder: Path) -> str:
    """A done run of ``station`` whose folder is ``folder`` (its record only: nothing executes)."""
    run_id = store.create_run({"station": station, "folder": str(folder)}, station=station, requested_by="tech",
                              scheduled_for=NEVER)
    store.set_state(run_id, "running")
    store.set_state(run_id, "done")
    return run_id


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser, service):
    with new_page(browser, service.url, safety_ms=SAFETY_MS) as pg:
        yield pg


def log_in(page, role: Role, hash_: str) -> None:
    page.goto(f"/{hash_}")  # the page asked for opens once logged in
    page.fill("#token", TOKENS[role].token)
    page.click("#login")
    expect(page.locator("#who-name")).to_contain_text(role.value)


# --- the contract the UI reads ------------------------------------------------------------------------

def test_the_api_serves_the_projection_uncertainty_the_report_screen_draws(service, solved_run):
    """covariance.json through the API: per camera a 13 x 16 grid over the image with the valid
    region the threshold says and the median of the observed samples (what the screen shows)."""
    run_id, cov = solved_run
    with service.client(Role.viewer) as c:
        detail = c.get(f"/api/runs/{run_id}").json()
        assert "covariance.json" in detail["files"]
        served = c.get(f"/api/runs/{run_id}/files/covariance.json").json()
    assert served == cov and served["format"] == "mfns-covariance/1"
    assert sorted(served["projection_uncertainty"]) == sorted(served["cameras"]) == ["x", "y", "z"]
    for cid, pu in served["projection_uncertainty"].items():
        sigma = np.array(pu["sigma_px"])
        assert sigma.shape == (len(pu["grid_y_px"]), len(pu["grid_x_px"])) == (13, 16)
        assert pu["grid_x_px"][0] == 0 and pu["grid_x_px"][-1] == 1279 and pu["grid_y_px"][-1] == 1023
        assert np.array_equal(np.array(pu["valid"]), sigma <= pu["threshold_px"]), cid
        observed = np.array(pu["observed"])
        assert 0 < observed.sum() < observed.size, cid
        assert pu["median_observed_px"] == pytest.approx(float(np.median(sigma[observed])), abs=1e-6), cid


def test_the_capture_step_emits_what_the_run_page_reads():
    """The run page reads frame_id, worst_ratio, worst and target_met of each predicted_sigma event."""
    tree = ast.parse((ROOT / "procedures" / "cpc.py").read_text(encoding="utf-8"))
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "emit"
             and n.args and isinstance(n.args[0], ast.Constant) and n.args[0].value == "predicted_sigma"]
    assert len(calls) == 1
    assert {k.arg for k in calls[0].keywords} >= {"frame_id", "worst_ratio", "worst", "target_met"}
    assert set(capture_events(1, *RECORDED[0])[-1][1]) == {k.arg for k in calls[0].keywords} | {"step"}


# --- the Report screen ----------------------------------------------------------------------------------

def cells_of(page) -> list[dict]:
    return page.eval_on_selector_all("#plot-uncertainty svg rect.cell", """els => els.map(e => ({
        row: +e.dataset.row, col: +e.dataset.col, sigma: e.dataset.sigma, observed: e.dataset.observed,
        valid: e.dataset.valid, fill: getComputedStyle(e).fill }))""")


def rgb(text: str) -> np.ndarray:
    return np.array([float(v) for v in re.findall(r"[\d.]+", text)[:3]])


def boundary_edges(mask: np.ndarray) -> int:
    """Cell edges between a cell of the mask and one outside it (or the image's edge)."""
    padded = np.pad(mask, 1)
    return int(np.sum(padded[1:, :] != padded[:-1, :]) + np.sum(padded[:, 1:] != padded[:, :-1]))


def expect_cells_as_in_the_file(page, cid: str, pu: dict) -> None:
    """Every cell of the heatmap is the file's sample, exactly (data-sigma is the JSON number as
    JavaScript prints it), with its observed and valid flags."""
    expect(page.locator("#uncertainty-summary")).to_have_attribute("data-camera", cid)
    cells = cells_of(page)
    assert len(cells) == np.array(pu["sigma_px"]).size
    for c in cells:
        r, k = c["row"], c["col"]
        assert float(c["sigma"]) == pu["sigma_px"][r][k], (cid, r, k)
        assert c["observed"] == str(pu["observed"][r][k]).lower() and c["valid"] == str(pu["valid"][r][k]).lower()


def test_the_report_screen_shows_the_files_projection_uncertainty_beside_the_residuals(page, solved_run):
    run_id, cov = solved_run
    log_in(page, Role.viewer, f"#/results/{run_id}")
    expect(page.locator("#plot-uncertainty svg.uncertainty")).to_be_visible()
    expect(page.locator("#plot-vectors svg.vectors")).to_be_visible()
    for cid, pu in cov["projection_uncertainty"].items():
        page.select_option("#vec-camera", cid)
        expect_cells_as_in_the_file(page, cid, pu)
        cells = cells_of(page)
        # and its colour says the same: the nearest colour-bar swatch holds the value (within one swatch)
        swatches = page.eval_on_selector_all("#plot-uncertainty .colour-bar rect.swatch",
                                             "els => els.map(e => [+e.dataset.value, getComputedStyle(e).fill])")
        vmax = float(page.locator("#plot-uncertainty svg.uncertainty").get_attribute("data-vmax"))
        values, colours = np.array([v for v, _ in swatches]), np.array([rgb(f) for _, f in swatches])
        width = vmax / len(swatches)
        assert vmax >= 2 * pu["threshold_px"] and values[0] == pytest.approx(width / 2)
        for c in cells:
            v = float(c["sigma"])
            shown = values[int(np.argmin(np.sum((colours - rgb(c["fill"])) ** 2, axis=1)))]
            assert abs(shown - min(v, vmax - width / 2)) <= width + 1e-12, (cid, c, shown)
        # the valid-intrinsics region's outline runs along the file's valid cells, and only there
        d = page.locator("#plot-uncertainty path.valid-outline").get_attribute("d")
        assert len(re.findall(r"M[^M]+", d)) == boundary_edges(np.array(pu["valid"]))
        assert page.locator("#plot-uncertainty path.valid-outline").get_attribute("data-threshold") == str(pu["threshold_px"])
        # the median where the boards covered the image: the file's, which is the median of those cells
        median = page.locator("#uncertainty-median")
        assert float(median.get_attribute("data-value")) == pu["median_observed_px"]
        assert median.inner_text() == f"{pu['median_observed_px']:.4f} px"
        # the same image frame and scale as the residual vectors beside it
        vec_box = page.locator("#plot-vectors svg.vectors").bounding_box()
        unc_box = page.locator("#plot-uncertainty svg.uncertainty").bounding_box()
        assert unc_box["width"] == pytest.approx(vec_box["width"], abs=1)
        vec_view = page.locator("#plot-vectors svg.vectors").get_attribute("viewBox").split()
        unc_view = page.locator("#plot-uncertainty svg.uncertainty").get_attribute("viewBox").split()
        assert vec_view[2] == unc_view[2]
        assert page.locator("#plot-vectors svg rect.image").get_attribute("height") == \
            page.locator("#plot-uncertainty svg rect.image-frame").get_attribute("height")
    table = page.locator("#uncertainty-table tbody tr")
    expect(table).to_have_count(3)
    page.locator(".plot-row.over-image").screenshot(path=str(SCREENSHOTS / "report-uncertainty.png"))
    assert not page.errors, page.errors


def test_a_damaged_covariance_file_is_refused_camera_by_camera_never_drawn_wrong(page, damaged_run):
    run_id, cov = damaged_run
    log_in(page, Role.viewer, f"#/results/{run_id}")
    expect(page.locator("#plot-uncertainty svg.uncertainty")).to_be_visible()
    expect_cells_as_in_the_file(page, "x", cov["projection_uncertainty"]["x"])
    for cid, why in (("y", "its sigma_px is not 13 rows of 16 samples"), ("z", "its valid cells are not those with 1σ ≤ threshold_px")):
        page.select_option("#vec-camera", cid)
        expect(page.locator("#uncertainty-missing")).to_contain_text(f"camera {cid} is not drawn: {why}")
        expect(page.locator("#plot-uncertainty svg")).to_have_count(0)
        expect(page.locator(f'#uncertainty-table tr[data-camera="{cid}"]')).to_contain_text("not shown")
        expect(page.locator("#plot-vectors svg.vectors")).to_be_visible()  # the residuals stay
    assert not page.errors, page.errors


# --- the run page during a hands-free capture --------------------------------------------------------------

def shown_sigma(page) -> dict:
    return {"met": page.locator("#sigma-badge").get_attribute("data-met"),
            "badge": page.locator("#sigma-badge").inner_text(),
            "ratio": float(page.locator("#sigma-worst").get_attribute("data-ratio")),
            "worst": page.locator("#sigma-worst").get_attribute("data-worst"),
            "points": page.locator("#predicted-sigma svg.sparkline circle.spark-point").count()}


def expect_last(page, fid: str, ratio: float, worst: str, count: int) -> None:
    """The panel shows the last event: its ratio, its target, met or not, and one point per frame."""
    expect(page.locator("#sigma-badge")).to_have_attribute("data-frame", fid)
    got = shown_sigma(page)
    assert got["ratio"] == ratio and got["worst"] == worst and got["points"] == count, got
    assert got["met"] == str(ratio <= 1.0).lower()
    assert got["badge"] == ("target met: yes" if ratio <= 1.0 else "target met: no")
    points = page.eval_on_selector_all("#predicted-sigma circle.spark-point", "els => els.map(e => +e.dataset.value)")
    assert points[-1] == ratio


def test_the_run_page_shows_the_predicted_sigma_frame_by_frame_and_after_a_reconnect(page, service):
    store, name = service.hub.store, next(iter(service.hub.workers))
    engine = service.hub.workers[name].engine
    run_id = store.create_run({"station": name, "free_frames": False, "skip": ["levelling", "laser_alignment"]},
                              station=name, requested_by="tech", scheduled_for=NEVER)
    store.set_state(run_id, "running")
    store.start_step(run_id, "preparation")
    store.finish_step(run_id, "preparation", {})
    store.start_step(run_id, "turntable_capture")
    emit = lambda type_, payload: engine._emit(None, type_, payload, run_id=run_id)  # noqa: E731 - as a step's ctx.emit
    emit("state", {"state": "running", "message": None})
    emit("step_started", {"step": "turntable_capture", "title": "Turntable capture", "operator": False, "attempt": 1})
    for n, (fid, ratio, worst) in enumerate(RECORDED[:OPENED_AT], start=1):
        for t, p in capture_events(n, fid, ratio, worst):
            emit(t, p)

    streams: list[str] = []
    page.on("request", lambda r: streams.append(r.url) if f"/runs/{run_id}/events/stream" in r.url else None)
    log_in(page, Role.viewer, f"#/run/{run_id}")
    expect(page.locator('.screen-inner[data-step="turntable_capture"]')).to_be_visible()
    # hands-free: the sequence leaves the hand-held frames out, and so does the list
    expect(page.locator('.step[data-step="free_frames"]')).to_have_attribute("data-state", "skipped")
    # opened mid-run: the stored events replayed, the panel as the 30th frame left it
    expect_last(page, *RECORDED[OPENED_AT - 1], OPENED_AT)
    expect(page.locator("#sigma-chip")).to_contain_text("target not met")
    # frame by frame, live
    for n in range(OPENED_AT + 1, LIVE_UNTIL + 1):
        for t, p in capture_events(n, *RECORDED[n - 1]):
            emit(t, p)
        expect_last(page, *RECORDED[n - 1], n)
    # the stream drops while frames 34-45 are taken (stored, never sent): the page reopens it after
    # the last event it saw and the store replays the rest, none twice
    seen = store.events(run_id, after=0, limit=10_000)[-1].seq
    for n in range(LIVE_UNTIL + 1, len(RECORDED) + 1):
        for t, p in capture_events(n, *RECORDED[n - 1]):
            store.append_event(run_id, t, p)
    opened = len(streams)
    for sub in [s for s in list(engine._subscriptions) if s.run_id == run_id]:
        sub.close()  # the service ends the page's stream, as a restart or a proxy would
    expect_last(page, *RECORDED[-1], len(RECORDED))
    assert len(streams) > opened and streams[opened].endswith(f"after={seen}"), (streams, seen)
    assert "target met: no" in page.locator("#sigma-badge").inner_text()
    # the next frame meets every target (a station whose turntable alone can): the badge says so
    for t, p in capture_events(len(RECORDED) + 1, "x-tt-14", 0.97, "x.projection", total=len(RECORDED) + 1):
        emit(t, p)
    expect_last(page, "x-tt-14", 0.97, "x.projection", len(RECORDED) + 1)
    expect(page.locator("#sigma-chip")).to_contain_text("target met")
    expect(page.locator("#sigma-worst")).to_contain_text("camera x: projection uncertainty")
    page.screenshot(path=str(SCREENSHOTS / "capture-predicted-sigma.png"))
    # the report screen carries the capture step's record of the plan's bound (outputs.predicted)
    shortfall = ["x.r_bk_b_z: predicted σ 0.6153 mm, target 0.1362 mm"]
    predicted = {"sigma": {}, "projection_px": {}, "worst_ratio": 4.52, "met": False, "shortfall": shortfall}
    emit("step_finished", {"step": "turntable_capture", "outputs": {"frames": 46, "retaken": [], "predicted": predicted}})
    emit("step_started", {"step": "report", "title": "Report", "operator": False, "attempt": 1})
    emit("step_finished", {"step": "report", "outputs": {"summary": {}}})
    page.click('.step[data-step="report"]')
    expect(page.locator("#report-predicted .badge")).to_have_attribute("data-met", "false")
    expect(page.locator("#report-predicted")).to_contain_text("worst σ / target 4.52")
    expect(page.locator("#report-predicted li")).to_have_text(shortfall)
    store.set_state(run_id, "aborting")
    store.set_state(run_id, "aborted", "test over")
    emit("state", {"state": "aborted", "message": "test over"})  # the page's stream ends with the run
    expect(page.locator("#run-state .badge")).to_have_text("aborted")
    assert not page.errors, page.errors
