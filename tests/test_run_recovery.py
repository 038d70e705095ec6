"""Recovery through the REST API, on the simulated station over its real transports: an early
confirm is refused with the reason (and the run detail says so beforehand), a step that fails for
want of data pauses the run and is redone to completion with nothing taken before lost, and a
Home from a dirty pose ends at the home pose."""

from __future__ import annotations

import httpx
import pytest

from procedures.cpc import MIN_FREE_FRAMES, planned_turntable_frames
from service.settings import Role
from simulators.station import StationThread
from service_helpers import ServiceThread, brisk, sse_events, wait_for


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper-misaligned", 5), 5) as st:
        yield st


@pytest.fixture(scope="module")
def svc(station, tmp_path_factory):
    with ServiceThread(tmp_path_factory.mktemp("service"), [station.station_file()]) as s:
        yield s


def sim(tech: httpx.Client, station_name: str, action: str, **body) -> None:
    r = tech.post(f"/api/stations/{station_name}/simulator", json={"action": action, **body})
    assert r.status_code == 200, r.text


def test_an_early_confirm_is_refused_and_a_failed_step_is_redone_to_completion(svc, station):
    name = station.station_file().name
    per_camera = 3
    config = {"skip": ["levelling", "laser_alignment", "solve", "verify", "report"],
              "turntable_frames_per_camera": per_camera}
    seen: dict = {"refusals": [], "frames": [], "offers": [], "detail_prompt": None}
    with svc.client(Role.technician) as tech:
        # a dirty lab: a board left held in front of camera x by an earlier run
        sim(tech, name, "hold_board", camera="x")
        run_id = tech.post("/api/runs", json={"station": name, "config": config}).json()["id"]
        free = {}
        for ev in sse_events(f"{svc.url}/api/runs/{run_id}/events/stream", Role.viewer):
            p = ev["payload"]
            if ev["type"] == "frame_captured":
                seen["frames"].append(p["frame_id"])
                if p["kind"] == "free":
                    cam = p["camera"]
                    free[cam] = free.get(cam, 0) + 1
                    if free[cam] == MIN_FREE_FRAMES - 1 and not seen["refusals"]:
                        # one early confirm at 3 free frames: the run detail says it would be refused ...
                        detail = tech.get(f"/api/runs/{run_id}").json()
                        seen["detail_prompt"] = detail["prompt"]
                        r = tech.post(f"/api/runs/{run_id}/confirm", json={"step": "free_frames", "inputs": {}})
                        seen["refusals"].append((r.status_code, r.json()))
                    if free[cam] >= MIN_FREE_FRAMES:
                        r = tech.post(f"/api/runs/{run_id}/confirm", json={"step": "free_frames", "inputs": {}})
                        if free[cam] == MIN_FREE_FRAMES and cam == "x":
                            seen["refusals"].append((r.status_code, r.json()))  # below the coverage target
                        r = tech.post(f"/api/runs/{run_id}/confirm", json={"step": "free_frames", "inputs": {
                            "override": True, "reason": "test: enough for Zhang's method"}})
                        assert r.status_code == 200, r.text
                        sim(tech, name, "put_board_down", camera=cam)
                    else:
                        sim(tech, name, "hold_board", camera=cam)
                elif p["kind"] == "turntable" and len([f for f in seen["frames"] if "-tt-" in f]) == 2 \
                        and not seen["offers"]:
                    sim(tech, name, "remove_board")  # the next turntable frame sees no board
            elif ev["type"] == "operator_prompt":
                if p.get("kind") == "hold_board":
                    sim(tech, name, "hold_board", camera=p["camera"])
                else:
                    assert tech.post(f"/api/runs/{run_id}/confirm", json={"step": p["step"], "inputs": {}}).status_code == 200
            elif ev["type"] == "redo_offered":
                seen["offers"].append(p)
            elif ev["type"] == "state" and p["state"] == "paused" and seen["offers"] and "redo_detail" not in seen:
                seen["redo_detail"] = tech.get(f"/api/runs/{run_id}").json()
                # a redo of a step that has not run is refused with the reason
                seen["bad_redo"] = tech.post(f"/api/runs/{run_id}/redo", json={"step": "verify"})
                sim(tech, name, "mount_board")
                r = tech.post(f"/api/runs/{run_id}/redo")
                assert r.status_code == 200, r.text
            elif ev["type"] == "state" and p["state"] in ("done", "failed", "aborted"):
                break
        final = tech.get(f"/api/runs/{run_id}").json()
        frames = tech.get(f"/api/runs/{run_id}/frames").json()
    assert final["state"] == "done", final["message"]

    # the early confirm: refused with the reason, and the detail said so before it was tried
    (code, body), (code2, body2) = seen["refusals"]
    assert code == 422 and body["error"] == "refused" and "needs at least 4" in body["message"], body
    assert code2 == 422 and "coverage target" in body2["message"] and "override" in body2["message"], body2
    prompt = seen["detail_prompt"]
    assert prompt["kind"] == "hold_board" and prompt["confirm_allowed"] is False
    assert "needs at least 4" in prompt["confirm_refusal"]
    assert prompt["requirements"]["min_frames"] == MIN_FREE_FRAMES and prompt["requirements"]["frames"] == 3

    # the board left held before the run was put down by Preparation: x's first free frame came after its prompt
    prep = next(s for s in final["steps"] if s["name"] == "preparation")
    assert any("camera x" in f for f in prep["outputs"]["lab_reset"]), prep["outputs"]

    # the failed step: paused with the reason and the redo on offer, then redone to completion
    (offer,) = seen["offers"]
    assert offer["step"] == "turntable_capture" and "retaken once" in offer["message"]
    detail = seen["redo_detail"]
    assert detail["state"] == "paused" and detail["redo"]["step"] == "turntable_capture"
    assert seen["bad_redo"].status_code == 409 and "cannot be redone" in seen["bad_redo"].json()["message"]
    capture = next(s for s in final["steps"] if s["name"] == "turntable_capture")
    assert capture["state"] == "done" and capture["attempts"] == 2
    # nothing taken before was lost or taken twice: every planned frame once, free frames kept
    planned = {p[0] for p in planned_turntable_frames(station.station_file(), per_camera)}
    ids = [f["frame_id"] for f in frames]
    assert len(ids) == len(set(ids))
    assert {i for i in ids if "-tt-" in i} == planned
    assert sorted(i for i in ids if "-free-" in i) == sorted(
        f"{c}-free-{n:02d}" for c in ("x", "y", "z") for n in range(1, MIN_FREE_FRAMES + 1))
    assert len(seen["frames"]) == len(set(seen["frames"]))  # no frame was captured again after the redo


def test_home_from_a_dirty_pose_ends_homed_at_the_home_pose(svc, station):
    name = station.station_file().name
    with svc.client(Role.technician) as tech:
        r = tech.post(f"/api/stations/{name}/jog", json={"main_deg": 30.0, "aux_deg": 10.0})
        assert r.status_code == 200, r.text
        main, aux = station.true_angles()
        assert abs(main - 30.0) < 0.01 and abs(aux - 10.0) < 0.01
        r = tech.post(f"/api/stations/{name}/home")
        assert r.status_code == 200, r.text
        reached = r.json()["reached"]
        assert reached["homed"] and reached["done"]
        assert abs(reached["main_deg"]) < 0.02 and abs(reached["aux_deg"]) < 0.02
        main, aux = station.true_angles()
        assert abs(main) < 1e-6 and abs(aux) < 1e-6, (main, aux)
        # idempotent: at home already, Home ends at home again
        again = tech.post(f"/api/stations/{name}/home").json()["reached"]
        assert again["homed"] and station.true_angles() == (main, aux)
        wait_for(lambda: tech.get(f"/api/stations/{name}/devices").json().get("turntable"), 30, "device status")


def test_a_preview_inside_its_own_run_is_served_and_never_a_500_around_an_abort(svc, station):
    name = station.station_file().name
    config = {"skip": ["levelling", "laser_alignment", "free_frames", "solve", "verify", "report"],
              "turntable_frames_per_camera": 3}
    with svc.client(Role.technician) as tech:
        run_id = tech.post("/api/runs", json={"station": name, "config": config}).json()["id"]
        wait_for(lambda: tech.get(f"/api/runs/{run_id}").json()["state"] == "waiting_for_operator", 120, "the prompt")
        # inside its own run's Preparation: a live frame with the board's corners, not a refusal
        r = tech.get(f"/api/stations/{name}/cameras/z/preview.jpg", params={"corners": True})
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/jpeg" and r.headers["X-Preview-Source"] == "live"
        assert int(r.headers["X-Corners-Found"]) > 0  # camera z faces the fixed board at the home pose
        assert tech.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}}).status_code == 200
        wait_for(lambda: any(e["type"] == "frame_captured" for e in tech.get(f"/api/runs/{run_id}/events").json()),
                 120, "a turntable frame")
        assert tech.post(f"/api/runs/{run_id}/abort").status_code == 200
        codes = set()
        for _ in range(15):  # across the abort, the cleanup and the idle session that follows
            r = tech.get(f"/api/stations/{name}/cameras/x/preview.jpg")
            codes.add(r.status_code)
            assert r.status_code in (200, 409, 503), r.text
            if r.status_code != 200:
                assert r.json()["message"]
        wait_for(lambda: tech.get(f"/api/runs/{run_id}").json()["state"] == "aborted", 60, "the abort")
        r = tech.get(f"/api/stations/{name}/cameras/x/preview.jpg")
        assert r.status_code == 200 and r.headers["X-Preview-Source"] == "live", r.text


def test_stop_during_a_jog_frees_the_table_at_once_and_a_jog_reports_in_position(svc, station):
    import threading
    name = station.station_file().name
    answers = {}
    with svc.client(Role.technician) as tech:
        assert tech.post(f"/api/stations/{name}/home").status_code == 200

        def long_jog():
            answers["jog"] = tech.post(f"/api/stations/{name}/jog",
                                       json={"main_deg": 300.0, "aux_deg": 0.0, "speed_deg_s": 10.0})

        t = threading.Thread(target=long_jog)
        t.start()
        wait_for(lambda: abs(station.true_angles()[0]) > 1.0, 30, "the jog to start")
        stop = tech.post(f"/api/stations/{name}/stop")
        assert stop.status_code == 200 and stop.json()["done"]
        t.join(20)
        assert not t.is_alive(), "the jog did not end with the stop"
        jog = answers["jog"]
        assert jog.status_code == 200, jog.text
        assert jog.json()["reached"]["stopped"] and not jog.json()["reached"]["in_position"]
        assert station.true_angles()[0] < 299.0
        # the table is movable again at once, and a jog that gets there says so
        again = tech.post(f"/api/stations/{name}/jog", json={"main_deg": 30.0, "aux_deg": 0.0})
        assert again.status_code == 200, again.text
        reached = again.json()["reached"]
        assert reached["in_position"] and reached["done"] and not reached["stopped"]
        assert abs(reached["main_deg"] - 30.0) < 0.011  # the reading: within the encoder's few arcsec
        assert tech.post(f"/api/stations/{name}/home").status_code == 200
