"""Faults through the service (issue 8): the service process killed mid-capture, an e-stop, a
camera that stops answering, and what the service writes to its log (never a token)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest

from drivers.station_file import dump_station
from procedures.cpc import VERIFY_PER_CAMERA, planned_turntable_frames
from procedures.store import SqliteRunStore
from service.settings import Role
from service_helpers import TOKENS, ServiceThread, brisk, follow_run, free_port, headers, sse_events, wait_for
from simulators.station import StationThread

ROOT = Path(__file__).resolve().parents[1]
FAST = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 8}


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper", 6), 6) as st:
        yield st




def start_service(tmp_path: Path, station_file: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "MFNS_TOKENS": json.dumps([t.model_dump(mode="json") for t in TOKENS.values()]),
           "MFNS_DB": str(tmp_path / "runs.sqlite"), "MFNS_RUNS_ROOT": str(tmp_path / "runs")}
    proc = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "serve", "--port", str(port), "--station", str(station_file),
                             "--log-level", "warning"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"mfns serve exited: {proc.stdout.read()[-2000:]}")
        try:
            if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("mfns serve did not come up")


def test_the_service_killed_mid_capture_then_restarted_resumes_and_loses_nothing(station, tmp_path):
    sf_path = tmp_path / "station.toml"
    sf_path.write_text(dump_station(station.station_file()))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    tech = headers(Role.technician)
    proc = start_service(tmp_path, sf_path, port)
    try:
        run_id = httpx.post(url + "/api/runs", json={"config": FAST}, headers=tech).json()["id"]
        wait_for(lambda: httpx.get(f"{url}/api/runs/{run_id}", headers=tech).json()["prompt"], what="the prompt")
        httpx.post(f"{url}/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}}, headers=tech)
        wait_for(lambda: len(httpx.get(f"{url}/api/runs/{run_id}/frames", headers=tech).json()) >= 10,
                 what="ten frames")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    store = SqliteRunStore(tmp_path / "runs.sqlite")
    before = {f.frame_id: f.sha256 for f in store.frames(run_id)}
    store.close()
    assert len(before) >= 10

    proc = start_service(tmp_path, sf_path, port)
    try:
        run = httpx.get(f"{url}/api/runs/{run_id}", headers=tech).json()
        assert run["state"] == "interrupted" and "process stopped" in run["message"]
        assert httpx.post(f"{url}/api/runs/{run_id}/resume", headers=tech).status_code == 200
        for _event in sse_events(f"{url}/api/runs/{run_id}/events/stream", Role.viewer):
            pass  # the stream ends after the run's terminal state
        run = httpx.get(f"{url}/api/runs/{run_id}", headers=tech).json()
        assert run["state"] == "done", run["message"]
        frames = httpx.get(f"{url}/api/runs/{run_id}/frames", headers=tech).json()
    finally:
        proc.terminate()
        proc.wait(60)
    # the frames of an uninterrupted run: the plan's, each once; the ones before the kill unchanged
    planned = planned_turntable_frames(station.station_file(), FAST["turntable_frames_per_camera"])
    turntable = sorted(f["frame_id"] for f in frames if f["kind"] == "turntable")
    assert turntable == sorted(p[0] for p in planned)
    assert len(frames) == len(planned) + 3 * VERIFY_PER_CAMERA
    after = {f["frame_id"]: f["sha256"] for f in frames}
    assert all(after[k] == v for k, v in before.items())
    folder = tmp_path / "runs" / run_id / "dataset"
    for f in frames:
        assert hashlib.sha256((folder / f["file"]).read_bytes()).hexdigest() == f["sha256"]


def test_an_emergency_stop_pauses_the_run_and_it_resumes_only_after_a_reset(station, tmp_path):
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        name = station.station_file().name
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        paused, armed = threading.Event(), []

        def on_event(ev):
            if ev["type"] == "frame_captured" and len(armed) == 0 and ev["payload"]["kind"] == "turntable":
                armed.append(ev["payload"]["frame_id"])
                httpx.post(station.control_url + "/faults", json={"fault": "estop", "when": "mid_move"}, timeout=10)
            if ev["type"] == "state" and ev["payload"]["state"] == "paused":
                paused.set()

        follower = threading.Thread(target=lambda: follow_run(svc, run_id, on_event=on_event), daemon=True)
        follower.start()
        assert paused.wait(300)
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "paused" and "emergency stop" in run["message"], run["message"]
        frames_at_pause = len(c.get(f"/api/runs/{run_id}/frames").json())

        # resuming with the stop still latched pauses again with the same reason; nothing is taken
        paused.clear()
        c.post(f"/api/runs/{run_id}/resume")
        assert paused.wait(120)
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "paused" and "emergency stop" in run["message"]
        assert len(c.get(f"/api/runs/{run_id}/frames").json()) == frames_at_pause
        assert c.post(f"/api/stations/{name}/jog", json={"main_deg": 0, "aux_deg": 0}).status_code == 409

        # the technician clears the stop (allowed while paused), then resumes: the run completes
        r = c.post(f"/api/stations/{name}/reset-fault")
        assert r.status_code == 200 and r.json()["status"]["estop_latched"] is False, r.text
        c.post(f"/api/runs/{run_id}/resume")
        follower.join(600)
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "done", run["message"]


def test_a_camera_that_stops_answering_fails_the_step_with_its_id(station, tmp_path):
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]

        armed = []

        def on_event(ev):  # after the first frame: camera y's next two frames stall (one try, one retry)
            if ev["type"] == "frame_captured" and not armed:
                armed.append(ev["payload"]["frame_id"])
                httpx.post(station.control_url + "/faults", json={"fault": "camera_stall", "camera": "y", "count": 2},
                           timeout=10)

        events = follow_run(svc, run_id, on_event=on_event)
        run = c.get(f"/api/runs/{run_id}").json()
    assert run["state"] == "failed" and "camera y" in run["message"], run["message"]
    assert any(e["type"] == "warning" and "retrying once" in e["payload"]["message"] for e in events)


def test_tokens_never_reach_a_log(station, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    with ServiceThread(tmp_path, [station.station_file()]) as svc:
        for role in Role:
            with svc.client(role) as c:
                c.get("/api/runs")
                c.post("/api/runs/none/abort")
                c.get("/api/stations")
        with svc.client(None) as c:
            c.get("/api/runs", headers={"Authorization": "Bearer guessed-token-that-is-long-enough"})
    text = caplog.text + "".join(p.read_text(errors="replace") for p in tmp_path.rglob("*.log"))
    for t in TOKENS.values():
        assert t.token not in text
    assert "guessed-token" not in text


@pytest.mark.parametrize("fault, reason, fix", [
    ("modbus_drop", None, None),  # the driver reconnects: no pause at all
    ("modbus_exception", "Modbus exception 4", "modbus_ok"),
    ("following_error", "following error", "reset-fault"),
])
def test_turntable_faults_mid_move_through_the_service(station, tmp_path, fault, reason, fix):
    """The fault matrix's turntable rows as the technician sees them: through the service, the run
    pauses with the device's reason, the technician clears it (through the UI's API) and resumes."""
    config = {**FAST, "turntable_frames_per_camera": 4}
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        name = station.station_file().name
        run_id = c.post("/api/runs", json={"config": config}).json()["id"]
        armed, pauses = [], []

        def on_event(ev):
            if ev["type"] == "frame_captured" and not armed:
                armed.append(True)
                httpx.post(station.control_url + "/faults", json={"fault": fault, "when": "mid_move"}, timeout=10)
            if ev["type"] == "state" and ev["payload"]["state"] == "paused":
                pauses.append(ev["payload"]["message"])
                if fix == "modbus_ok":
                    httpx.post(station.control_url + "/faults", json={"fault": "modbus_ok"}, timeout=10)
                else:
                    assert c.post(f"/api/stations/{name}/reset-fault").status_code == 200
                c.post(f"/api/runs/{run_id}/resume")

        follow_run(svc, run_id, on_event=on_event)
        run = c.get(f"/api/runs/{run_id}").json()
        frames = c.get(f"/api/runs/{run_id}/frames").json()
    assert run["state"] == "done", run["message"]
    if reason is None:
        assert pauses == []
    else:
        assert len(pauses) == 1 and reason in pauses[0], pauses
    served = station.turntable_server.log()["served_positions"]
    for f in frames:  # no position recorded that the controller did not serve
        assert any(abs(f["reading_main_deg"] - p[0]) < 1e-9 and abs(f["reading_aux_deg"] - p[1]) < 1e-9
                   for p in served), f["frame_id"]
    assert len([f for f in frames if f["kind"] == "turntable"]) == 3 * 4
