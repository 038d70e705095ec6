"""The service's REST API against the real app on uvicorn, SQLite, and the simulated station over
its real transports: every endpoint and role, a run start to end, the queue, schedules, restart
and resume, errors, CORS, migrations, a locked database."""

from __future__ import annotations

import io
import sqlite3
import threading
import time
import zipfile
from datetime import datetime, timedelta, timezone

import pytest

from procedures.cpc import VERIFY_PER_CAMERA
from procedures.store import MIGRATIONS, SCHEMA_VERSION, SqliteRunStore
from service.settings import Role
from simulators.station import StationThread
from service_helpers import ServiceThread, brisk, follow_run, headers, wait_for

FAST = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 8}
ROLE_BELOW = {Role.technician: Role.viewer, Role.scheduler: Role.technician, Role.admin: Role.scheduler}


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper-misaligned", 3), 3) as st:
        yield st


@pytest.fixture(scope="module")
def other_station():
    """For the services started and stopped by one test: the module's service keeps its own."""
    with StationThread(brisk("paper-misaligned", 4), 4) as st:
        yield st


@pytest.fixture(scope="module")
def svc(station, tmp_path_factory):
    with ServiceThread(tmp_path_factory.mktemp("service"), [station.station_file()]) as s:
        yield s



def state_of(client, run_id):
    return client.get(f"/api/runs/{run_id}").json()["state"]


# --- auth ------------------------------------------------------------------------------------

def _operations(app):
    for path, ops in app.openapi()["paths"].items():
        for method, op in ops.items():
            yield method.upper(), path, op


def _concrete(path: str, station: str) -> str:
    return (path.replace("{station}", station).replace("{run_id}", "no-such-run").replace("{camera}", "x")
            .replace("{name}", "result.json"))


def test_health_and_docs_need_no_token(svc):
    with svc.client(None) as c:
        h = c.get("/api/health")
        assert h.status_code == 200 and h.json()["schema_version"] == SCHEMA_VERSION
        assert c.get("/openapi.json").status_code == 200
        assert c.get("/docs").status_code == 200


def test_every_api_operation_refuses_a_missing_or_unknown_token(svc, station):
    name = station.station_file().name
    checked = 0
    with svc.client(None) as c:
        for method, path, _op in _operations(svc.app):
            if path == "/api/health":
                continue
            url = _concrete(path, name)
            for hdr in ({}, {"Authorization": "Bearer not-a-token-of-this-service"}, {"Authorization": "Basic eDp5"}):
                r = c.request(method, url, headers=hdr, json={})
                assert r.status_code == 401, (method, url, hdr, r.status_code, r.text)
                body = r.json()
                assert body["error"] == "unauthenticated" and "token" in body["message"]
            checked += 1
    assert checked >= 25


WRITES = {  # (method, path) -> the least role, and a valid body
    ("POST", "/api/runs"): (Role.technician, {"config": {"skip": ["levelling"]}}),
    ("POST", "/api/runs/{run_id}/pause"): (Role.technician, None),
    ("POST", "/api/runs/{run_id}/resume"): (Role.technician, None),
    ("POST", "/api/runs/{run_id}/abort"): (Role.technician, None),
    ("POST", "/api/runs/{run_id}/redo"): (Role.technician, None),
    ("POST", "/api/runs/{run_id}/confirm"): (Role.technician, {"step": "preparation", "inputs": {}}),
    ("POST", "/api/stations/{station}/jog"): (Role.technician, {"main_deg": 0, "aux_deg": 0}),
    ("POST", "/api/stations/{station}/home"): (Role.technician, None),
    ("POST", "/api/stations/{station}/stop"): (Role.technician, None),
    ("POST", "/api/stations/{station}/reset-fault"): (Role.technician, None),
    ("POST", "/api/stations/{station}/simulator"): (Role.technician, {"action": "place_accelerometer", "on": "none"}),
    ("GET", "/api/stations/{station}/cameras/{camera}/preview.jpg"): (Role.technician, None),
    ("PUT", "/api/stations/{station}/queue"): (Role.scheduler, {"order": []}),
    ("POST", "/api/uploads/solve"): (Role.technician, None),
    ("POST", "/api/stations/{station}/commission"): (Role.admin, {"frames": 2}),
    ("GET", "/api/stations/{station}/commission"): (Role.admin, None),
}


def test_every_write_needs_its_role_and_the_role_below_gets_403(svc, station):
    name = station.station_file().name
    operations = {(m, p) for m, p, _ in _operations(svc.app)}
    writes = {(m, p) for m, p in operations if m != "GET"}
    assert writes <= set(WRITES), f"a write without a role in this test: {writes - set(WRITES)}"
    with svc.client(None) as c:
        for (method, path), (role, body) in WRITES.items():
            below = ROLE_BELOW[role]
            r = c.request(method, _concrete(path, name), headers=headers(below), json=body)
            assert r.status_code == 403, (method, path, below, r.status_code, r.text)
            assert role.value in r.json()["message"]
        # and every read is open to a viewer
        for method, path, _op in _operations(svc.app):
            if method == "GET" and (method, path) not in WRITES and "stream" not in path:
                r = c.get(_concrete(path, name), headers=headers(Role.viewer))
                assert r.status_code in (200, 404), (path, r.status_code, r.text)
    assert all(r.requested_by != "viewer-user" for r in svc.hub.store.list_runs(station=name))


def test_scheduling_for_a_time_needs_the_scheduler_role_and_waits_for_it(svc, station):
    name = station.station_file().name
    later = (datetime.now(timezone.utc) + timedelta(hours=1)).isoformat()
    with svc.client(Role.technician) as tech, svc.client(Role.scheduler) as sched:
        r = tech.post("/api/runs", json={"station": name, "config": FAST, "scheduled_for": later})
        assert r.status_code == 403 and "scheduler" in r.json()["message"]
        r = sched.post("/api/runs", json={"station": name, "config": FAST, "scheduled_for": later})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        time.sleep(3 * svc.hub.workers[name].scheduler_interval_s)
        assert state_of(sched, run_id) == "queued"  # the station is free, but it is not time yet
        assert sched.post(f"/api/runs/{run_id}/abort").json()["state"] == "aborted"


def test_whoami_names_the_holder(svc):
    with svc.client(Role.scheduler) as c:
        assert c.get("/api/whoami").json() == {"name": "scheduler-user", "role": "scheduler"}


# --- errors, limits, CORS --------------------------------------------------------------------

def test_errors_are_json_with_a_message_a_person_can_act_on(svc, station):
    name = station.station_file().name
    with svc.client(Role.admin) as c:
        r = c.get("/api/runs/nope")
        assert r.status_code == 404 and r.json() == {"error": "not_found",
                                                     "message": "no run 'nope'; GET /api/runs lists the runs"}
        r = c.post("/api/runs", json={"config": {"skipp": ["levelling"]}})
        assert r.status_code == 422 and "skipp" in r.json()["message"]
        r = c.post("/api/runs", json={"config": {"skip": ["levitation"]}})
        assert r.status_code == 422 and "skip" in r.json()["message"]
        r = c.post("/api/runs", json={"station": "elsewhere"})
        assert r.status_code == 404 and name in r.json()["message"]
        r = c.get("/api/nothing-here")
        assert r.status_code == 404 and r.json()["error"] == "not_found"
        r = c.post("/api/runs", content=b"{" + b" " * 2_000_000 + b"}", headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and r.json()["error"] == "too_large"
        chunks = (b"{" if i == 0 else b" " * 100_000 for i in range(30))  # no length declared: chunked
        r = c.post("/api/runs", content=chunks, headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and "limit" in r.json()["message"]
        r = c.get(f"/api/stations/{name}/cameras/q/preview.jpg")
        assert r.status_code == 404 and "'x'" in r.json()["message"]


def test_cors_is_closed_by_default(svc):
    with svc.client(None) as c:
        pre = c.options("/api/runs", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})
        assert "access-control-allow-origin" not in pre.headers
        r = c.get("/api/health", headers={"Origin": "http://evil.example"})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


def test_cors_answers_only_the_configured_origins(other_station, tmp_path):
    with ServiceThread(tmp_path, [other_station.station_file()], cors_origins=["http://station-screen.lab"]) as s, \
            s.client(None) as c:
        ok = c.options("/api/runs", headers={"Origin": "http://station-screen.lab",
                                             "Access-Control-Request-Method": "POST",
                                             "Access-Control-Request-Headers": "authorization"})
        assert ok.headers.get("access-control-allow-origin") == "http://station-screen.lab"
        bad = c.options("/api/runs", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})
        assert "access-control-allow-origin" not in bad.headers


def test_jog_out_of_range_is_refused_before_anything_reaches_the_controller(svc, station):
    name = station.station_file().name
    with svc.client(Role.technician) as c:
        for body in ({"main_deg": 361, "aux_deg": 0}, {"main_deg": 0, "aux_deg": -96},
                     {"main_deg": 0, "aux_deg": 0, "speed_deg_s": 999}):
            r = c.post(f"/api/stations/{name}/jog", json=body)
            assert r.status_code == 422 and "nothing was sent" in r.json()["message"], r.text
        r = c.post(f"/api/stations/{name}/jog", content=b'{"main_deg": NaN, "aux_deg": 0}',
                   headers={"Content-Type": "application/json"})
        assert r.status_code == 422
    seen = station.turntable_server.log()["written_targets"]
    assert all(abs(t[0]) <= 360 and abs(t[1]) <= 95 for t in seen), seen


# --- a run, the queue, the station -----------------------------------------------------------

def test_a_run_end_to_end_with_the_queue_results_exports_and_history(svc, station):
    name = station.station_file().name
    with svc.client(Role.technician) as tech, svc.client(Role.scheduler) as sched:
        assert tech.post(f"/api/stations/{name}/home").status_code == 200
        first = tech.post("/api/runs", json={"station": name, "config": FAST}).json()
        assert first["state"] == "queued" and first["requested_by"] == "technician-user"
        events: list[dict] = []
        follower = threading.Thread(target=lambda: events.extend(follow_run(svc, first["id"])), daemon=True)
        follower.start()
        wait_for(lambda: state_of(tech, first["id"]) in ("running", "waiting_for_operator"), what="the first run")

        # while it runs: the station is owned, a second and third start are queued, never interleaved
        r = tech.post(f"/api/stations/{name}/jog", json={"main_deg": 1, "aux_deg": 0})
        assert r.status_code == 409 and "during a run" in r.json()["message"]
        second = tech.post("/api/runs", json={"station": name, "config": FAST}).json()
        third = tech.post("/api/runs", json={"station": name, "config": FAST}).json()
        assert (second["queue_position"], third["queue_position"]) == (1, 2)
        r = sched.put(f"/api/stations/{name}/queue", json={"order": [second["id"]]})
        assert r.status_code == 409 and "each queued run" in r.json()["message"]
        r = sched.put(f"/api/stations/{name}/queue", json={"order": [third["id"], second["id"]]})
        assert [q["id"] for q in r.json()] == [third["id"], second["id"]]
        assert [q["queue_position"] for q in sched.get(f"/api/stations/{name}/queue").json()] == [1, 2]
        assert tech.post(f"/api/runs/{second['id']}/abort").json()["state"] == "aborted"

        follower.join(600)
        assert not follower.is_alive()
        detail = tech.get(f"/api/runs/{first['id']}").json()
        assert detail["state"] == "done", detail["message"]
        assert [(s["name"], s["state"]) for s in detail["steps"]] == [
            (n, "done") for n in ("preparation", "turntable_capture", "solve", "verify", "report")]

        # the reordered third run is next; abort it before it takes long
        wait_for(lambda: state_of(tech, third["id"]) != "queued", what="the third run to start")
        tech.post(f"/api/runs/{third['id']}/abort")
        wait_for(lambda: state_of(tech, third["id"]) == "aborted", what="the third run to abort")

    # the stream: every stored event once, in order, ending with the terminal state
    seqs = [e["seq"] for e in events]
    assert seqs == list(range(1, len(seqs) + 1))
    assert events[-1]["type"] == "state" and events[-1]["payload"]["state"] == "done"
    with svc.client(Role.viewer) as view:
        stored = view.get(f"/api/runs/{first['id']}/events", params={"limit": 10000}).json()
        assert [e["seq"] for e in stored] == seqs
        replay = follow_run(svc, first["id"])  # a finished run's stream replays and ends
        assert [e["seq"] for e in replay] == seqs

        result = view.get(f"/api/runs/{first['id']}/result").json()
        assert set(result["cameras"]) == {"x", "y", "z"}
        assert all(c["sigma"]["euler_213_deg"][0] > 0 for c in result["cameras"].values())
        paper = view.get(f"/api/runs/{first['id']}/result", params={"method": "paper"})
        assert paper.status_code == 200 and paper.json()["method"] == "paper"
        files = view.get(f"/api/runs/{first['id']}").json()["files"]
        assert {"result.json", "covariance.json", "report.html", "camchain.yaml", "camera-x.yml", "run.log"} <= set(files)
        cov = view.get(f"/api/runs/{first['id']}/files/covariance.json")
        assert cov.status_code == 200 and cov.json()["format"] == "mfns-covariance/1"
        report = view.get(f"/api/runs/{first['id']}/files/report.html")
        assert report.status_code == 200 and report.headers["content-type"].startswith("text/html")
        assert first["id"] in report.text
        yml = view.get(f"/api/runs/{first['id']}/files/camera-x.yml")
        assert yml.status_code == 200 and "camera_matrix" in yml.text
        for bad in ("../runs.sqlite", "..%2Fruns.sqlite", "dataset", "%2e%2e"):
            assert view.get(f"/api/runs/{first['id']}/files/{bad}").status_code == 404
        z = zipfile.ZipFile(io.BytesIO(view.get(f"/api/runs/{first['id']}/folder.zip").content))
        names = z.namelist()
        frames = svc.hub.store.frames(first["id"])
        assert len([n for n in names if n.endswith(".png")]) == len(frames)
        assert all(n.startswith(f"{first['id']}/") and ".." not in n for n in names)

        residuals = view.get(f"/api/runs/{first['id']}/residuals").json()
        assert set(residuals["per_camera"]) == {"x", "y", "z"}
        assert all(0 < v < 1.0 for v in residuals["per_camera"].values()), residuals["per_camera"]
        vec = next(iter(residuals["vectors"].values()))
        assert len(vec["points"][0]) == 4 and vec["width"] == 1280

        history = view.get(f"/api/stations/{name}/history").json()
        assert history[-1]["run_id"] == first["id"] and set(history[-1]["cameras"]) == {"x", "y", "z"}

    # the preview at a pose the run took sees the whole board
    pose = next(f for f in frames if f.kind == "turntable" and f.camera == "x")
    with svc.client(Role.technician) as tech:
        r = tech.post(f"/api/stations/{name}/jog", json={"main_deg": pose.reading_main_deg,
                                                         "aux_deg": pose.reading_aux_deg})
        assert r.status_code == 200, r.text
        img = tech.get(f"/api/stations/{name}/cameras/x/preview.jpg", params={"corners": "true"})
        assert img.status_code == 200 and img.content[:2] == b"\xff\xd8"
        board = station.station_file().board
        assert int(img.headers["X-Corners-Found"]) == board.inner_corners[0] * board.inner_corners[1]
        def settled():  # the monitor's snapshot is taken every 0.5 s: one from after the move
            snap = tech.get(f"/api/stations/{name}/devices").json()
            t = snap.get("turntable")
            return snap if t and not t["moving"] and abs(t["main_deg"] - pose.reading_main_deg) < 0.01 else None

        snap = wait_for(settled, what="the monitor to show the table where the jog left it")
        assert snap["session"] == "idle" and snap["turntable"]["homed"]


def test_the_simulator_hands_work_only_on_a_simulated_station(svc, station):
    name = station.station_file().name
    with svc.client(Role.technician) as tech:
        r = tech.post(f"/api/stations/{name}/simulator", json={"action": "hold_board", "camera": "y"})
        assert r.status_code == 200 and "y" in r.json()["state"]["held_boards"]
        r = tech.post(f"/api/stations/{name}/simulator", json={"action": "put_board_down", "camera": "y"})
        assert r.status_code == 200 and "y" not in r.json()["state"]["held_boards"]
        r = tech.post(f"/api/stations/{name}/simulator", json={"action": "turn_board", "rotation_deg": [45, 0, 0]})
        assert r.status_code == 422


# --- restart, migrations, a locked database --------------------------------------------------

def test_a_run_interrupted_by_a_service_stop_is_resumed_by_the_next_service(other_station, tmp_path):
    sf = other_station.station_file()
    with ServiceThread(tmp_path, [sf]) as svc:
        with svc.client(Role.technician) as c:
            run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
            wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["prompt"], what="the preparation prompt")
            c.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}})
            wait_for(lambda: len(svc.hub.store.frames(run_id)) >= 4, what="four frames")
    store = SqliteRunStore(tmp_path / "runs.sqlite")
    assert store.get_run(run_id).state.value == "interrupted"
    before = {f.frame_id: f.sha256 for f in store.frames(run_id)}
    store.close()
    with ServiceThread(tmp_path, [sf]) as svc:
        with svc.client(Role.technician) as c:
            assert run_id in c.get(f"/api/stations/{sf.name}").json()["interrupted"]
            assert c.post(f"/api/runs/{run_id}/resume").json()["action"] == "resume"
            follow_run(svc, run_id)
            assert state_of(c, run_id) == "done"
        after = {f.frame_id: f.sha256 for f in svc.hub.store.frames(run_id)}
    assert all(after[k] == v for k, v in before.items())  # nothing retaken, nothing lost
    assert len(after) == 3 * (FAST["turntable_frames_per_camera"] + VERIFY_PER_CAMERA)


def test_an_older_database_is_migrated_when_the_service_opens_it(station, tmp_path):
    db = tmp_path / "runs.sqlite"
    with sqlite3.connect(db) as c:
        c.executescript(MIGRATIONS[1])
        c.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
        c.execute("INSERT INTO schema_version VALUES (1)")
        c.execute("INSERT INTO runs (id, state, config, station, requested_by, created, updated) VALUES "
                  "('old-run', 'done', '{}', 'elsewhere', 'someone', '2025-01-01T00:00:00Z', '2025-01-01T00:00:00Z')")
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.viewer) as c:
        assert c.get("/api/health").json()["schema_version"] == SCHEMA_VERSION
        assert c.get("/api/runs/old-run").json()["requested_by"] == "someone"


def test_a_locked_database_answers_503_and_changes_nothing(station, tmp_path):
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        before = len(c.get("/api/runs").json())
        locker = sqlite3.connect(tmp_path / "runs.sqlite", isolation_level=None)
        locker.execute("BEGIN EXCLUSIVE")
        try:
            r = c.post("/api/runs", json={"config": FAST})
            assert r.status_code == 503 and "locked" in r.json()["message"]
            assert r.headers["Retry-After"]
        finally:
            locker.execute("ROLLBACK")
            locker.close()
        assert len(c.get("/api/runs").json()) == before
