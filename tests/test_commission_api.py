"""``POST/GET /api/stations/{station}/commission``: the doctor's checks run by the service on the station's
worker, for an admin, against one simulated station (shared by the module): it passes on the healthy
station with each check arriving as it completes; an injected fault (a saturated board) is named, and camera
set-up writes the station file when asked; the report survives a restart; viewers and technicians are
refused; and it is refused with the reason while a run is active on the station.
"""

from __future__ import annotations

import httpx
import pytest

from drivers.station_file import dump_station, load_station
from service.settings import Role
from service_helpers import ServiceThread, brisk, wait_for
from simulators.station import StationThread

pytestmark = pytest.mark.xdist_group("test_commission_api")  # one station and service for the module, with --dist loadgroup

BOARD_CAMERA = "z"  # the camera that sees the board at the table's zero pose on the paper station


@pytest.fixture(scope="module")
def sim():
    with StationThread(brisk("paper", 7), 7) as st:
        yield st


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("commission")


@pytest.fixture(scope="module")
def station_path(sim, root):
    path = root / "station.toml"
    path.write_text(dump_station(sim.station_file()))
    return path


def service(root, station_path) -> ServiceThread:
    """The service on the station, knowing its file (as `mfns serve --station FILE` does)."""
    svc = ServiceThread(root, [load_station(station_path)])
    svc.settings.stations = [station_path]
    return svc


@pytest.fixture(scope="module")
def svc(root, station_path):
    with service(root, station_path) as s:
        yield s


@pytest.fixture(scope="module")
def name(station_path):
    return load_station(station_path).name


def fault(sim, fault_name: str, **extra) -> None:
    httpx.post(sim.control_url + "/faults", json={"fault": fault_name, **extra}, timeout=10).raise_for_status()


def finished(admin: httpx.Client, name: str, seen: list[dict] | None = None) -> dict:
    """Poll the report until the check has ended (each report seen while it runs kept in ``seen``)."""
    def look() -> dict | None:
        report = admin.get(f"/api/stations/{name}/commission").json()
        if report["state"] == "running":
            if seen is not None:
                seen.append(report)
            return None
        return report
    return wait_for(look, 300, "the commissioning check to end")


def home(svc, name: str) -> None:
    """The table homed at (0, 0), where camera z sees the board (a run aborted mid-capture leaves it elsewhere)."""
    with svc.client(Role.technician) as tech:
        r = tech.post(f"/api/stations/{name}/home")
        assert r.status_code == 200, r.text


def by_check(report: dict) -> dict[tuple[str, str], dict]:
    return {(c["device"], c["check"]): c for c in report["checks"]}


def test_only_an_admin_may_commission_and_nothing_is_reported_before(svc, name, station_path, tmp_path):
    with service(tmp_path, station_path) as fresh, fresh.client(Role.admin) as admin:  # its own folders: no report
        r = admin.get(f"/api/stations/{name}/commission")
        assert r.status_code == 404 and "not been commissioned" in r.json()["message"]
    before = svc.hub.workers[name].commission_report
    with svc.client(Role.admin) as admin:
        r = admin.post("/api/stations/elsewhere/commission", json={})
        assert r.status_code == 404
        r = admin.post(f"/api/stations/{name}/commission", json={"write_station_file": True})
        assert r.status_code == 422 and "setup_cameras" in r.text
        r = admin.post(f"/api/stations/{name}/commission", json={"frames": 1})
        assert r.status_code == 422
    for role in (Role.viewer, Role.technician, Role.scheduler):
        with svc.client(role) as c:
            r = c.post(f"/api/stations/{name}/commission", json={})
            assert r.status_code == 403 and "admin" in r.json()["message"], (role, r.text)
            assert c.get(f"/api/stations/{name}/commission").status_code == 403
    assert svc.hub.workers[name].commission_report == before  # nothing was started


def test_the_healthy_station_passes_check_by_check_and_the_report_survives_a_restart(svc, name, root, station_path):
    home(svc, name)
    with svc.client(Role.technician) as tech, svc.client(Role.admin) as admin:
        r = admin.post(f"/api/stations/{name}/commission", json={"frames": 2})
        assert r.status_code == 202, r.text
        started = r.json()
        assert started["state"] == "running" and started["requested_by"] == "admin-user"
        # while it runs the devices are the check's: a second check and a jog are refused with the reason
        again = admin.post(f"/api/stations/{name}/commission", json={"frames": 2})
        assert again.status_code == 409 and "being commissioned already" in again.json()["message"]
        jog = tech.post(f"/api/stations/{name}/jog", json={"main_deg": 1, "aux_deg": 0})
        assert jog.status_code == 409 and "commissioned" in jog.json()["message"]
        # a preview too (it used to take the check's StationBusy for a run starting: a stale frame or a 503
        # about "run None")
        preview = tech.get(f"/api/stations/{name}/cameras/{BOARD_CAMERA}/preview.jpg")
        assert preview.status_code == 409 and "commissioned" in preview.json()["message"], preview.text[:200]
        # a run created meanwhile waits in the queue, queued (it used to be started at once and sit "running"
        # with no step, waiting for the devices), and starts when the check has ended
        run = tech.post("/api/runs", json={"station": name, "config": {"skip": ["levelling"]}}).json()
        seen: list[dict] = []
        try:
            def ended() -> dict | None:
                state = tech.get(f"/api/runs/{run['id']}").json()["state"]
                report = admin.get(f"/api/stations/{name}/commission").json()
                if report["state"] == "running":  # so it was running when the run's state was read
                    assert state == "queued", state
                    seen.append(report)
                    return None
                return report
            report = wait_for(ended, 300, "the commissioning check to end")
        finally:
            tech.post(f"/api/runs/{run['id']}/abort")
            wait_for(lambda: tech.get(f"/api/runs/{run['id']}").json()["state"] == "aborted", 120, "the abort")
    assert report["state"] == "done" and report["verdict"] == "warn", report  # x and y do not see the board
    assert report["started"] == started["started"] and report["finished"]
    # the checks arrived one by one, in the order they completed, the turntable first
    counts = [len(s["checks"]) for s in seen]
    assert counts == sorted(counts) and any(0 < n < len(report["checks"]) for n in counts)
    assert [c["device"] for c in report["checks"]][:2] == ["turntable", "turntable"]
    found = by_check(report)
    move = found[("turntable", "small move")]
    assert move["status"] == "pass" and f"camera {BOARD_CAMERA} saw the board move" in move["detail"]
    assert found[("accelerometer", "noise")]["status"] == "pass"
    for cid in ("x", "y", "z"):
        assert found[(f"camera {cid}", "frames")]["values"]["good"] == 2
        assert found[(f"camera {cid}", "packet size")]["values"]["packet_size_bytes"] == 1500
    assert found[(f"camera {BOARD_CAMERA}", "histogram")]["status"] == "pass"
    warns = [c for c in report["checks"] if c["status"] != "pass"]
    assert {(c["device"], c["check"]) for c in warns} == {("camera x", "histogram"), ("camera y", "histogram")}
    assert all("board in this camera's view" in c["advice"] for c in warns)
    assert report["summary"] == {"pass": len(report["checks"]) - 2, "warn": 2, "fail": 0}
    # kept on disk: a service started again on the same folders gives the same report
    with service(root, station_path) as again, again.client(Role.admin) as admin:
        assert admin.get(f"/api/stations/{name}/commission").json() == report


def test_a_saturated_board_is_named_and_camera_setup_writes_the_station_file(svc, sim, name, station_path):
    home(svc, name)
    fault(sim, "camera_saturate", camera=BOARD_CAMERA)
    exposure_before = load_station(station_path).cameras[BOARD_CAMERA].exposure_us
    try:
        with svc.client(Role.admin) as admin:
            r = admin.post(f"/api/stations/{name}/commission", json={"frames": 2, "move": False,
                                                                     "setup_cameras": True, "write_station_file": True})
            assert r.status_code == 202, r.text
            report = finished(admin, name)
    finally:
        fault(sim, "camera_ok", camera=BOARD_CAMERA)
    assert report["state"] == "done" and report["verdict"] == "fail", report
    failed = [c for c in report["checks"] if c["status"] == "fail"]
    assert [(c["device"], c["check"]) for c in failed] == [(f"camera {BOARD_CAMERA}", "histogram")]
    assert "saturated" in failed[0]["detail"] and "exposure" in failed[0]["advice"]
    assert ("turntable", "small move") not in by_check(report)  # move: false
    setup = report["camera_setup"]
    proposal = setup["proposals"][BOARD_CAMERA]
    assert setup["written"] and set(setup["proposals"]) == {BOARD_CAMERA}  # x and y see no board
    assert proposal["exposure_us"] < exposure_before / 4 and proposal["saturated_fraction"] == 0.0
    written = load_station(station_path).cameras[BOARD_CAMERA]
    assert written.exposure_us == pytest.approx(proposal["exposure_us"], rel=1e-3)
    assert station_path.with_name(station_path.name + ".bak").exists()
    assert svc.hub.workers[name].station.cameras[BOARD_CAMERA].exposure_us == written.exposure_us  # used from now on
    # as it was, for the next tests: the file, and the service's copy of it (the proposal suits 8x the light)
    station_path.write_text(station_path.with_name(station_path.name + ".bak").read_text())
    svc.hub.workers[name].station = load_station(station_path)


def test_refused_while_a_run_captures_on_the_station(svc, name):
    config = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 6}
    with svc.client(Role.technician) as tech, svc.client(Role.admin) as admin:
        run = tech.post("/api/runs", json={"station": name, "config": config}).json()
        try:
            def capturing() -> bool:  # answering Preparation's prompts (the technician's confirm) on the way
                detail = tech.get(f"/api/runs/{run['id']}").json()
                if detail["prompt"]:
                    tech.post(f"/api/runs/{run['id']}/confirm", json={"step": detail["prompt"]["step"], "inputs": {}})
                return any(st["name"] == "turntable_capture" and st["state"] == "running" for st in detail["steps"])
            wait_for(capturing, 180, "the run to capture")
            before = svc.hub.workers[name].commission_report
            r = admin.post(f"/api/stations/{name}/commission", json={"frames": 2})
            assert r.status_code == 409 and f"executing run {run['id']}" in r.json()["message"]
            assert "abort the run or wait" in r.json()["message"]
        finally:
            tech.post(f"/api/runs/{run['id']}/abort")
            wait_for(lambda: tech.get(f"/api/runs/{run['id']}").json()["state"] == "aborted", 120, "the abort")
        assert svc.hub.workers[name].commission_report == before  # none was started


# --- the Commission page, in Debian's Chromium against the module's service ---------------------------

def test_the_commission_page_shows_each_devices_checks_and_the_verdict(svc, name):
    import re

    import playwright.sync_api as playwright_sync
    from browser_helpers import SCREENSHOTS, chromium, new_page
    from service_helpers import TOKENS

    expect = playwright_sync.expect
    home(svc, name)
    shots = SCREENSHOTS / "commission"
    shots.mkdir(parents=True, exist_ok=True)
    with chromium() as browser, new_page(browser, svc.url) as page:
        # a technician has no Commission entry, and the page says who may
        page.goto("/")
        page.fill("#token", TOKENS[Role.technician].token)
        page.click("#login")
        expect(page.locator("#who-name")).to_contain_text("technician")
        expect(page.locator('#nav a[data-nav="commission"]')).to_be_hidden()
        page.goto("/#/commission")
        expect(page.locator("#commission-refused")).to_contain_text("needs the admin role")
        page.click("#logout")
        # an admin sees the last report's date, starts the check and watches the checks arrive
        page.fill("#token", TOKENS[Role.admin].token)
        page.click("#login")
        page.click('#nav a[data-nav="commission"]')
        # the last report's date, or that there is none (when this test runs first on its own service)
        expect(page.locator("#commission-last")).to_contain_text(re.compile("Last report:|not been commissioned"))
        page.fill("#commission-frames", "2")
        page.uncheck("#commission-move")
        page.click("#commission-start")
        expect(page.locator("#commission-verdict-badge")).to_have_text("WARN")
        expect(page.locator("#commission-last")).to_contain_text("Last report:")
        expect(page.locator("#commission-start")).to_be_enabled()
        page.screenshot(path=str(shots / "01-report.png"), full_page=True)
        sections = page.locator("section.commission-device")
        devices = [sections.nth(i).get_attribute("data-device") for i in range(sections.count())]
        assert devices == ["turntable", "accelerometer", "camera x", "camera y", "camera z", "cameras"]
        z = page.locator('section[data-device="camera z"]')
        expect(z.locator('tr[data-check="histogram"] .badge')).to_have_text("pass")
        expect(z.locator('tr[data-check="packet size"]')).to_contain_text("GevSCPSPacketSize 1500 bytes")
        x = page.locator('section[data-device="camera x"]')
        expect(x.locator('tr[data-check="histogram"][data-status="warn"] .advice')).to_contain_text(
            "put the board in this camera's view")
        assert not page.errors, page.errors
    report = svc.hub.workers[name].commission_report
    assert report["state"] == "done" and report["options"]["move"] is False and report["verdict"] == "warn"


def test_a_report_the_service_stopped_during_is_kept_as_interrupted(station_path, tmp_path):
    import json

    from service.worker import StationWorker

    sf = load_station(station_path)
    worker = StationWorker(sf, None, tmp_path / "runs")  # never started: only its report is read
    worker.commission_path.parent.mkdir(parents=True)
    worker.commission_path.write_text(json.dumps({
        "station": sf.name, "state": "running", "requested_by": "admin-user", "started": "2026-01-02T03:04:05+00:00",
        "finished": None, "options": {"frames": 2, "move": True, "setup_cameras": False, "write_station_file": False},
        "checks": [{"device": "turntable", "check": "reachable", "status": "pass", "detail": "answers", "advice": "",
                    "values": {}}], "verdict": None, "summary": {}, "camera_setup": None, "error": None}))
    report = worker._load_commission_report()
    assert report["state"] == "interrupted" and "stopped during the check" in report["error"]
    assert len(report["checks"]) == 1  # what was found before stays
    from service.models import CommissionReport

    assert CommissionReport.model_validate(report).state == "interrupted"  # as GET answers it
    worker.commission_path.write_text("{not json")
    assert worker._load_commission_report() is None  # a damaged file is no report (and said in the log)


def test_a_report_file_that_is_json_but_not_a_report_is_none(station_path, tmp_path):
    """A report file that parses as JSON but is not a report (a list, one missing its fields, a wrong state)
    is no report: the worker still starts (a list used to raise AttributeError out of start()) and GET
    answers 404, not a 500 from the response model."""
    import json

    from service.worker import StationWorker

    worker = StationWorker(load_station(station_path), None, tmp_path / "runs")  # never started
    worker.commission_path.parent.mkdir(parents=True)
    for damaged in ([], "done", {"state": "done"}, {"station": "s", "state": "exploded", "requested_by": "a",
                                                   "started": "2026-01-02T03:04:05+00:00", "options": {}}):
        worker.commission_path.write_text(json.dumps(damaged))
        assert worker._load_commission_report() is None, damaged


def test_a_stop_during_the_check_ends_it_interrupted_and_frees_the_table(svc, name):
    """The Stop button during a commissioning check: the check ends (interrupted, saying so), the driver
    stopping the table on its way out, and the table is free for the technician at once. It used to send
    the stop over a second connection (a serial line has one owner) while the check went on moving."""
    home(svc, name)
    with svc.client(Role.technician) as tech, svc.client(Role.admin) as admin:
        r = admin.post(f"/api/stations/{name}/commission", json={"frames": 2})
        assert r.status_code == 202, r.text
        stop = tech.post(f"/api/stations/{name}/stop")
        assert stop.status_code == 200, stop.text
        report = finished(admin, name)
        assert report["state"] == "interrupted" and "Stop" in report["error"], report
        jog = tech.post(f"/api/stations/{name}/jog", json={"main_deg": 0, "aux_deg": 0})
        assert jog.status_code == 200 and jog.json()["reached"]["in_position"], jog.text
    home(svc, name)
