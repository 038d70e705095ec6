"""Issue 14.2: a station's identity does not depend on a port, and a run whose station is gone is
interrupted at start and can still be ended through the API, with the reason (never a 404)."""

from __future__ import annotations

import pytest

from procedures.store import RunState, SqliteRunStore
from service.settings import Role
from service_helpers import ServiceThread, brisk
from simulators.station import StationThread


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper", 3), 3) as st:
        yield st


def _orphan(db, state: RunState) -> str:
    """A run of a station no service drives any more, left ``state`` by a process that stopped."""
    store = SqliteRunStore(db)
    run_id = store.create_run({"station": "sim-paper-33991"}, station="sim-paper-33991", requested_by="tech")
    if state is not RunState.queued:
        store.set_state(run_id, RunState.running)
        if state is not RunState.running:
            store.set_state(run_id, state)
    store.close()
    return run_id


def test_a_run_of_a_station_gone_is_interrupted_at_start_and_can_be_aborted_with_the_reason(station, tmp_path):
    run_id = _orphan(tmp_path / "runs.sqlite", RunState.waiting_for_operator)
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "interrupted" and "waiting_for_operator" in run["message"]
        r = c.post(f"/api/runs/{run_id}/resume")
        assert r.status_code == 409 and "sim-paper-33991" in r.json()["message"] and "abort" in r.json()["message"]
        r = c.post(f"/api/runs/{run_id}/pause")
        assert r.status_code == 409
        r = c.post(f"/api/runs/{run_id}/abort")
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "aborted"
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "aborted" and "sim-paper-33991" in run["message"]
        last = c.get(f"/api/runs/{run_id}/events").json()[-1]
        assert last["type"] == "state" and last["payload"]["state"] == "aborted"
        again = c.post(f"/api/runs/{run_id}/abort")
        assert again.status_code == 409 and "aborted already" in again.json()["message"]


def test_a_queued_run_of_a_station_gone_can_be_aborted(station, tmp_path):
    run_id = _orphan(tmp_path / "runs.sqlite", RunState.queued)
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        assert c.get(f"/api/runs/{run_id}").json()["state"] == "queued"
        r = c.post(f"/api/runs/{run_id}/abort")
        assert r.status_code == 200 and r.json()["state"] == "aborted"


def test_a_viewer_cannot_abort_an_orphaned_run(station, tmp_path):
    run_id = _orphan(tmp_path / "runs.sqlite", RunState.paused)
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.viewer) as c:
        assert c.post(f"/api/runs/{run_id}/abort").status_code == 403
        assert c.get(f"/api/runs/{run_id}").json()["state"] == "interrupted"
