"""The information-based capture planner (solver/info_planner.py), `mfns plan`, and a hands-free run.

The planner works on a station's nominal numbers; these tests hold its figures against the
Cramér-Rao bound of solver/crlb.py, its travel times against the simulated turntable's own
motion model, its poses against the limits and the board's visibility, and a hands-free run
(free_frames = false, through the engine and the simulated station) against the simulator's truth.
Planning a station takes a few seconds, so plans are made once per module.
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from procedures.cpc import info_plan
from simulators.scene import load_scenario
from simulators.station import StationThread
from simulators.turntable_model import trapezoid_pieces
from solver.crlb import cramer_rao
from solver.dataset import load_dataset, load_result
from solver.frames import rotation_error_body_deg
from solver.info_planner import (
    Candidate, MotionProfile, PlannerStation, Targets, capture_order, default_targets, frame_information, plan_capture,
    predict, prepare,
)
from solver.planning import board_view

ROOT = Path(__file__).resolve().parents[1]


def scenario_station(scenario, **geometry_changes) -> PlannerStation:
    tt = scenario.turntable
    geometry = dataclasses.replace(scenario.geometry(), **geometry_changes)
    return PlannerStation(geometry, scenario.board.spec.object_points(),
                          MotionProfile(tt.max_speed_deg_s, tt.accel_deg_s2, tt.settle_s),
                          tt.accuracy_arcsec, scenario.corner_noise_px, scenario.capture.margin_px)


@pytest.fixture(scope="module")
def paper_planning():
    return prepare(scenario_station(load_scenario("paper")))


@pytest.fixture(scope="module")
def paper_plans(paper_planning):
    return {True: plan_capture(paper_planning, free_frames=True), False: plan_capture(paper_planning, free_frames=False)}


def test_move_times_follow_the_simulated_turntables_trapezoid():
    """The planner's travel time is the simulated table's own: trapezoid per axis, longer axis, then settling."""
    m = MotionProfile(max_speed_deg_s=20.0, accel_deg_s2=10.0, settle_s=0.3)
    for delta in (0.5, 5.0, 40.0, 40.0001, 170.0):
        sim = sum(d for _, d in trapezoid_pieces(0.0, 0.0, delta, 20.0, 10.0))
        assert m.axis_time_s(delta) == pytest.approx(sim, rel=1e-9), delta
    assert m.move_time_s((0.0, 0.0), (90.0, 5.0)) == pytest.approx(90.0 / 20 + 20.0 / 10 + 0.3)
    assert m.move_time_s((10.0, 3.0), (10.0, 3.0)) == 0.0


def test_the_predicted_sigma_is_the_cramer_rao_bound_of_the_same_frames(rendered_capture):
    """Frame by frame information with the nuisances marginalised gives the figures of `mfns crlb`."""
    ds = load_dataset(rendered_capture("paper", 1))
    scenario = load_scenario("paper")
    station = scenario_station(scenario)
    truth = ds.truth_frames()
    cands = []
    for f in ds.manifest.frames:
        if f.kind == "turntable":
            cands.append(Candidate(f.camera, "turntable", (f.turntable_deg.main, f.turntable_deg.aux)))
        else:
            t = truth[f.id]
            cands.append(Candidate(f.camera, "free", None, tuple(t.rvec), tuple(t.tvec_mm)))
    rig, infos = frame_information(station, cands)
    weights = {c: np.zeros((9, 9)) for c in rig.camera_ids}
    predicted = predict(rig, infos, weights)
    bound = cramer_rao(ds, 0.1)
    for c in rig.camera_ids:
        got, want = predicted.camera(c), bound.camera_bounds(c)
        np.testing.assert_allclose(got["rotation_body_deg"], want["rotation_body_deg"], rtol=0.02)
        np.testing.assert_allclose(got["position_in_body_mm"], want["position_in_body_mm"], rtol=0.02)
        np.testing.assert_allclose(got["intrinsics"], want["intrinsics"], rtol=0.02)
    np.testing.assert_allclose(predicted.turntable()["rotation_deg"], bound.turntable_bounds()["rotation_deg"], rtol=0.02)


def test_every_planned_pose_is_within_the_limits_and_shows_the_whole_board(paper_planning, paper_plans):
    g = paper_planning.station.geometry
    for plan in paper_plans.values():
        assert plan.poses
        for p in plan.poses:
            main, aux = p.reading_deg
            assert g.main_limits_deg[0] <= main <= g.main_limits_deg[1]
            assert g.aux_limits_deg[0] <= aux <= g.aux_limits_deg[1]
            assert board_view(g, p.camera_id, main, aux, paper_planning.station.margin_px).visible, p
        assert set(plan.frames_per_camera()) == {"x", "y", "z"}
        assert min(plan.frames_per_camera().values()) >= 4
        # The motion time is the profile's over the poses in their order, from the zero pose.
        assert plan.motion_s == pytest.approx(paper_planning.station.motion.sequence_time_s([p.reading_deg for p in plan.poses]))


def test_narrow_limits_are_honoured():
    """A table limited to main -100..100 and aux -80..80: the planner stays inside, tilted views included."""
    station = scenario_station(load_scenario("paper"), main_limits_deg=(-100.0, 100.0), aux_limits_deg=(-80.0, 80.0))
    plan = plan_capture(prepare(station), free_frames=False)
    readings = np.array([p.reading_deg for p in plan.poses])
    assert readings[:, 0].min() >= -100 and readings[:, 0].max() <= 100
    assert readings[:, 1].min() >= -80 and readings[:, 1].max() <= 80
    assert np.any((np.abs(readings[:, 0]) > 1) & (np.abs(readings[:, 1]) > 1)), "some views turn both axes"
    for p in plan.poses:
        assert board_view(station.geometry, p.camera_id, *p.reading_deg, station.margin_px).visible


def test_with_free_frames_kept_the_plan_meets_todays_sigma_in_less_motion(paper_planning, paper_plans):
    plan, base = paper_plans[True], paper_planning.baseline
    assert plan.met, plan.shortfall
    ext = paper_planning.rig.extrinsic_index()
    assert np.all(plan.prediction.sigma[ext] <= base.prediction.sigma[ext] * 1.0005)
    assert plan.motion_s < base.motion_s


def test_exchanges_keep_every_target_met_and_never_lengthen_the_motion(paper_planning, paper_plans):
    """The exchange pass (one or two frames for one) starts from the greedy's plan, so its motion
    is at most the greedy's, and every target stays met at the model level (the planner's bound)."""
    greedy = plan_capture(paper_planning, free_frames=True, exchange=False)
    plan = paper_plans[True]
    assert greedy.met and plan.met
    assert plan.motion_s <= greedy.motion_s + 1e-9
    assert len({(p.camera_id, p.reading_deg) for p in plan.poses}) == len(plan.poses), "a pose twice"


def test_in_todays_motion_time_no_sigma_is_above_todays_and_most_are_well_below(paper_planning):
    """Same time: today's σ first in the least motion, then the rest of today's motion time spent
    towards half today's σ. The motion stays within today's, no extrinsic σ ends above today's and
    the median component falls below 0.8x (the bound on the nominal station, as planned)."""
    base, today = paper_planning.baseline, default_targets(paper_planning)
    half = Targets(today.extrinsic * 0.5, {c: v * 0.5 for c, v in today.projection_px.items()})
    plan = plan_capture(paper_planning, free_frames=True, targets=half, time_budget_s=base.motion_s, floor=today)
    assert plan.motion_s <= base.motion_s + 1e-9
    ext = paper_planning.rig.extrinsic_index()
    ratio = plan.prediction.sigma[ext] / base.prediction.sigma[ext]
    assert ratio.max() <= 1.0005 and np.median(ratio) < 0.8, ratio
    g = paper_planning.station.geometry
    for p in plan.poses:
        assert board_view(g, p.camera_id, *p.reading_deg, paper_planning.station.margin_px).visible, p


def test_the_certificates_plan_section_says_what_it_does_not_know():
    """A capture on today's sweeps has no predicted σ, and says so; a run that recorded no plan says that."""
    from solver.certificate import _plan_section

    html = _plan_section({"planner": "sweeps through the facing pose", "hands_free": False, "turntable_frames": 32,
                          "per_camera": {"x": 11, "y": 10, "z": 11}, "free_frames": 30, "motion_s": 59.84})
    assert "No predicted σ" in html and "data-value='32'" in html and "data-value='59.84'" in html
    assert "not recorded" in _plan_section(None)


def test_a_station_the_turntable_cannot_calibrate_alone_is_told_so_with_the_figures():
    """Camera z alone, aux held within ±1°: the main axis only turns z's view in its image plane, so
    the focal length (and so the projection and r_bk_b along the optic axis) is barely constrained.
    The planner says which targets it misses with both figures and asks for hand-held frames that close the gap."""
    paper = load_scenario("paper")
    g = paper.geometry()
    station = scenario_station(paper, cameras={"z": g.cameras["z"]}, aux_limits_deg=(-1.0, 1.0))
    planning = prepare(station)
    plan = plan_capture(planning, free_frames=False)
    assert not plan.met
    assert plan.shortfall and all(re.search(r"predicted σ [0-9.e+-]+.*target [0-9.e+-]+", s) for s in plan.shortfall)
    assert any(s.startswith("z.projection") for s in plan.shortfall), plan.shortfall
    assert 1 <= len(plan.free_requests) <= 12
    for r in plan.free_requests:
        assert r.camera_id == "z" and 0 <= r.centre_px[0] < 1280 and 0 <= r.centre_px[1] < 1024
    # With the requested frames every target of camera z is met.
    after = plan.free_prediction
    ratio = after.projection_px["z"] / plan.targets.projection_px["z"]
    assert ratio <= 1.0005
    ext = planning.rig.extrinsic_index()
    assert np.all(after.sigma[ext] <= plan.targets.extrinsic[ext] * 1.0005)


def test_mfns_plan_prints_the_poses_the_motion_time_and_every_extrinsic_sigma(tmp_path):
    out = subprocess.run([sys.executable, "-m", "cli.main", "plan", "--station", "sim", "--scenario", "paper",
                          "--no-free-frames", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["free_frames"] == 0 and doc["frames"] == len(doc["poses"]) > 0 and doc["motion_s"] > 0
    assert len(doc["predicted_sigma"]) == 3 * 6 + 6
    assert all(v is not None and v > 0 for v in doc["predicted_sigma"].values())
    # paper's cameras need the depth a hand-held board gives: stated, and the fewest frames asked for
    assert not doc["met"] and doc["shortfall"] and doc["free_frame_requests"]


@pytest.fixture(scope="module")
def brisk_paper():
    with StationThread(load_scenario("paper").with_brisk_turntable(), 4) as st:
        yield st


def test_a_hands_free_run_through_the_service_completes_and_agrees_with_the_truth_within_3_sigma(tmp_path, brisk_paper):
    """Run config free_frames = false through the REST API: no hand-held frames, the planner's poses
    with the bound after each frame in the events, then solve and verify; every camera parameter
    and the turntable within 3σ of the simulator's truth."""
    from service.settings import Role
    from service_helpers import ServiceThread, follow_run

    sf = brisk_paper.station_file()
    with ServiceThread(tmp_path, [sf]) as svc:
        with svc.client(Role.technician) as c:
            assert c.post("/api/runs", json={"config": {"free_frames": "no"}}).status_code == 422
            r = c.post("/api/runs", json={"config": {"free_frames": False, "skip": ["levelling", "laser_alignment"]}})
            assert r.status_code in (200, 201), r.text
            run_id = r.json()["id"]
        events = follow_run(svc, run_id)
        store = svc.hub.store
        assert store.get_run(run_id).state.value == "done", store.get_run(run_id).message
        frames = store.frames(run_id)
        report = store.step_outputs(run_id)["report"]
    assert not [e for e in events if e["type"] == "operator_prompt" and e["payload"].get("kind") == "hold_board"]
    assert not [f for f in frames if f.kind == "free"]
    planned = capture_order(info_plan(sf))
    assert [f.frame_id for f in frames if f.kind == "turntable"] == [p[0] for p in planned]
    bound = [e["payload"] for e in events if e["type"] == "predicted_sigma"]
    assert [b["frame_id"] for b in bound] == [p[0] for p in planned]
    assert bound[-1]["worst_ratio"] < bound[0]["worst_ratio"]
    # The report carries the planner's bound of the captured plan beside the result's σ.
    assert report["predicted"]["worst_ratio"] == pytest.approx(bound[-1]["worst_ratio"])
    assert len(report["predicted"]["sigma"]) == 24 and report["predicted"]["shortfall"]
    # ... and the plan it followed: the planner's frames, no hand-held frame, the motion time of its moves.
    plan = report["plan"]
    assert plan["hands_free"] and plan["free_frames"] == 0 and plan["turntable_frames"] == len(planned)
    assert plan["motion_s"] == pytest.approx(info_plan(sf).motion_s, abs=0.01)
    assert set(report["predicted"]["target"]) == set(report["predicted"]["sigma"])
    folder = tmp_path / "runs" / run_id
    cert = (folder / "report.html").read_text()
    assert "Capture plan" in cert and f"data-value='{plan['motion_s']!r}'" in cert
    worst = re.search(r"id='plan-worst-ratio' data-value='([^']+)'", cert)
    assert worst and float(worst.group(1)) == pytest.approx(bound[-1]["worst_ratio"])
    for name, sigma in report["predicted"]["sigma"].items():
        row = re.search(rf"data-parameter='{re.escape(name)}'><td>[^<]*</td><td class=\"num\" data-value=\"([^\"]+)\"", cert)
        assert row and float(row.group(1)) == pytest.approx(sigma), name
    ds = load_dataset(folder / "dataset")
    truth, result = ds.truth_result(), load_result(folder / "result.json")
    for cid, cam in result.cameras.items():
        t, s = truth.cameras[cid], cam.sigma
        rot = rotation_error_body_deg(np.array(cam.rotation_cam_to_body), np.array(t.rotation_cam_to_body))
        pos = np.array(cam.position_in_body_mm) - np.array(t.position_in_body_mm)
        assert np.all(np.abs(rot) < 3 * np.array(s.rotation_body_deg)), (cid, rot, s.rotation_body_deg)
        assert np.all(np.abs(pos) < 3 * np.array(s.position_in_body_mm)), (cid, pos, s.position_in_body_mm)
        i, ti = cam.intrinsics, t.intrinsics
        for name in ("fx", "fy", "cx", "cy"):
            assert abs(getattr(i, name) - getattr(ti, name)) < 3 * getattr(s, name), (cid, name)
        assert np.all(np.abs(np.array(i.dist) - np.array(ti.dist)) < 3 * np.array(s.dist) + 1e-12), (cid, i.dist)
    tt, ts = result.turntable, truth.turntable
    d_origin = np.array(tt.origin_in_world_mm) - np.array(ts.origin_in_world_mm)
    assert np.all(np.abs(d_origin) < 3 * np.array(tt.sigma.origin_in_world_mm)), d_origin
    d_rot = rotation_error_body_deg(np.array(tt.rotation_tt_to_world), np.array(ts.rotation_tt_to_world))
    assert np.all(np.abs(d_rot) < 3 * np.array(tt.sigma.euler_213_deg) + 1e-4), d_rot
