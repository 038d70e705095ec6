"""method=joint and method=paper on a rendered capture, judged against the simulator's truth."""

from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from solver.calibrate import calibrate_joint, check_frames
from solver.crlb import cramer_rao
from solver.dataset import Gauge, load_dataset, load_result
from solver.exports import kalibr_camchain, opencv_yaml
from solver.frames import matrix_to_rotvec, rotation_error_body_deg, rvec_tvec_to_pose
from solver.initial import ObservabilityError, PoseView, initial_rig
from solver.pipeline import detect_dataset, solve_joint_dataset, solve_paper_dataset

N_SIGMA = 4.0


@pytest.fixture(scope="module")
def paper_dataset(rendered_capture):
    return load_dataset(rendered_capture("paper", 1))


@pytest.fixture(scope="module")
def detected(paper_dataset):
    return detect_dataset(paper_dataset)


@pytest.fixture(scope="module")
def joint(paper_dataset, detected):
    return solve_joint_dataset(paper_dataset, detected)


def _sizes(dataset):
    return {c.id: (c.width, c.height) for c in dataset.manifest.cameras}


def test_every_rendered_frame_is_detected(detected, paper_dataset):
    assert detected.rejected == {}
    assert len(detected.observations) == len(paper_dataset.manifest.frames)


def test_joint_recovers_the_truth_within_4_sigma(paper_dataset, joint):
    result, _ = joint
    truth = paper_dataset.truth_result()
    for cid, cam in result.cameras.items():
        true = truth.cameras[cid]
        s = cam.sigma
        rot = rotation_error_body_deg(np.array(cam.rotation_cam_to_body), np.array(true.rotation_cam_to_body))
        assert np.all(np.abs(rot) <= N_SIGMA * np.array(s.rotation_body_deg)), (cid, rot, s.rotation_body_deg)
        pos = np.array(cam.position_in_body_mm) - np.array(true.position_in_body_mm)
        assert np.all(np.abs(pos) <= N_SIGMA * np.array(s.position_in_body_mm)), (cid, pos, s.position_in_body_mm)
        for name in ("fx", "fy", "cx", "cy"):
            err = getattr(cam.intrinsics, name) - getattr(true.intrinsics, name)
            assert abs(err) <= N_SIGMA * getattr(s, name), (cid, name, err, getattr(s, name))
        dist_err = np.array(cam.intrinsics.dist) - np.array(true.intrinsics.dist)
        assert np.all(np.abs(dist_err) <= N_SIGMA * np.array(s.dist)), (cid, dist_err, s.dist)
    tt, tt_true = result.turntable, truth.turntable
    rot = rotation_error_body_deg(np.array(tt.rotation_tt_to_world), np.array(tt_true.rotation_tt_to_world))
    assert np.linalg.norm(rot) < N_SIGMA * np.linalg.norm(tt.sigma.euler_213_deg)
    pos = np.array(tt.origin_in_world_mm) - np.array(tt_true.origin_in_world_mm)
    assert np.all(np.abs(pos) <= N_SIGMA * np.array(tt.sigma.origin_in_world_mm)), (pos, tt.sigma.origin_in_world_mm)


def test_joint_meets_the_papers_bar_with_room_to_spare(joint):
    """The paper's result is 0.1° per Euler angle and 0.6 mm per component (1σ)."""
    result, _ = joint
    for cam in result.cameras.values():
        assert max(cam.sigma.rotation_body_deg) < 0.02
        assert max(cam.sigma.position_in_body_mm) < 0.6


def test_reported_sigma_agrees_with_the_cramer_rao_bound(paper_dataset, joint, detected):
    """At its own estimated corner noise the joint's formal σ is the bound for these frames and corners
    (the systematic check may only add to it)."""
    result, solution = joint
    bound = cramer_rao(paper_dataset, solution.sigma_px, observations=detected.observations)
    formal = np.sqrt(np.diag(solution.covariance_formal))
    assert np.all(solution.sigma() >= formal * (1 - 1e-9))
    ratio = formal / np.where(bound.sigma > 0, bound.sigma, 1.0)
    extrinsic = [i for k in range(3) for i in range(solution.layout.camera_offset(k) + 9, solution.layout.camera_offset(k) + 15)]
    assert np.all((ratio[extrinsic] > 0.8) & (ratio[extrinsic] < 1.25)), ratio[extrinsic]


def test_euler_angles_on_the_nominal_branch(joint):
    result, _ = joint
    assert abs(result.cameras["y"].euler_213_deg[0]) > 90  # Table 3's camera Y: phi = 90.16
    assert abs(result.cameras["x"].euler_213_deg[1] + 90.35) < 0.1


def test_joint_is_unchanged_by_the_detector_that_starts_at_the_other_end(paper_dataset, joint):
    """findChessboardCornersSB starts where findChessboardCorners ends (a 180° turn); the colour
    rule must map both into the physical board frame, or C_k^b would be off by 180°."""
    sb = detect_dataset(paper_dataset, method="sb")
    result_sb, _ = solve_joint_dataset(paper_dataset, sb)
    result, _ = joint
    for cid in result.cameras:
        rot = rotation_error_body_deg(np.array(result_sb.cameras[cid].rotation_cam_to_body),
                                      np.array(result.cameras[cid].rotation_cam_to_body))
        assert np.linalg.norm(rot) < 0.1, (cid, rot)


def test_paper_method_is_close_but_less_accurate(paper_dataset, detected, joint):
    paper = solve_paper_dataset(paper_dataset, detected)
    truth = paper_dataset.truth_result()
    joint_result, _ = joint
    paper_err, joint_err = [], []
    for cid in truth.cameras:
        t = np.array(truth.cameras[cid].position_in_body_mm)
        paper_err.append(np.abs(np.array(paper.cameras[cid].position_in_body_mm) - t).max())
        joint_err.append(np.abs(np.array(joint_result.cameras[cid].position_in_body_mm) - t).max())
        rot = rotation_error_body_deg(np.array(paper.cameras[cid].rotation_cam_to_body),
                                      np.array(truth.cameras[cid].rotation_cam_to_body))
        assert np.linalg.norm(rot) < 0.1
    assert max(paper_err) < 5.0
    assert max(joint_err) < max(paper_err)


def test_paper_method_claims_no_extrinsic_sigma_it_did_not_estimate(paper_dataset, detected, tmp_path):
    """method=paper estimates no σ for the extrinsics: they are null in result.json, never 0, and
    every reader (the result model, navigation's rig, the CLI summary) takes null as unknown."""
    from cli.solve_commands import summary_table
    from solver.dataset import to_json
    from solver.navigation import Rig

    paper = solve_paper_dataset(paper_dataset, detected)
    path = tmp_path / "result-paper.json"
    path.write_bytes(to_json(paper))
    raw = json.loads(path.read_text())
    for cid, cam in raw["cameras"].items():
        sig = cam["sigma"]
        assert sig["euler_213_deg"] is None and sig["rotation_body_deg"] is None and sig["position_in_body_mm"] is None
        assert all(sig[k] > 0 for k in ("fx", "fy", "cx", "cy")) and all(v > 0 for v in sig["dist"])
    back = load_result(path)
    assert back.cameras["x"].sigma.position_in_body_mm is None
    rig = Rig.from_result(back)
    assert np.all(rig.cameras["x"].sigma[9:] == 0) and np.all(rig.cameras["x"].sigma[:4] > 0)
    vec = back.cameras["x"].sigma.vector()
    assert np.isnan(vec[9:]).all() and np.isfinite(vec[:9]).all()
    table = summary_table(back)
    line = next(ln for ln in table.splitlines() if ln.startswith("camera x "))
    assert "±" not in line and "nan" not in table.lower()


def test_gauge_by_caliper_gives_the_same_rig(paper_dataset, detected, joint):
    result, _ = joint
    b_z = result.body_origin_in_world_mm[2]
    caliper, _ = calibrate_joint(detected.observations, _sizes(paper_dataset), Gauge(body_origin_world_z_mm=b_z))
    for cid in result.cameras:
        assert np.allclose(caliper.cameras[cid].position_in_body_mm, result.cameras[cid].position_in_body_mm, atol=0.01)
    assert abs(caliper.gauge.model_extra["derived_mount_height_mm"] - 107.8) < 0.3


def test_refuses_rotations_about_one_axis_only(paper_dataset, detected):
    """Camera Z turned about Z_t alone: C_t^w's rotation about that axis is confounded with C_z^b."""
    frames = [f for f in detected.observations
              if f.camera_id == "z" and (f.kind == "free" or f.reading_deg[1] == 0.0)]
    assert len({f.reading_deg for f in frames if f.kind == "turntable"}) >= 4
    with pytest.raises(ObservabilityError, match="C_t_w.*auxiliary"):
        check_frames(frames, ["z"])
    views = []
    for f in frames:
        if f.kind == "turntable":
            t = paper_dataset.truth_frames()[f.frame_id]
            views.append(PoseView(f.frame_id, "z", *f.reading_deg, *rvec_tvec_to_pose(t.rvec, t.tvec_mm)))
    with pytest.raises(ObservabilityError, match="C_t_w: the turntable frames turn about one axis only"):
        initial_rig(views, paper_dataset.manifest.gauge, ["z"])


def test_refuses_a_camera_with_too_few_frames(paper_dataset, detected):
    frames = [f for f in detected.observations if not (f.camera_id == "x" and f.frame_id != "x-tt-01")]
    with pytest.raises(ObservabilityError, match="camera 'x'"):
        calibrate_joint(frames, _sizes(paper_dataset), paper_dataset.manifest.gauge)


def test_refuses_a_camera_without_turntable_frames(paper_dataset, detected):
    frames = [f for f in detected.observations if not (f.camera_id == "y" and f.kind == "turntable")]
    with pytest.raises(ObservabilityError, match="turntable frame"):
        calibrate_joint(frames, _sizes(paper_dataset), paper_dataset.manifest.gauge)


def test_refuses_without_gauge(paper_dataset, detected):
    with pytest.raises(ValueError, match="gauge"):
        calibrate_joint(detected.observations, _sizes(paper_dataset), Gauge.model_construct())


def test_exports_read_back_with_opencv(paper_dataset, joint):
    result, _ = joint
    text = opencv_yaml(result, "z", 1280, 1024)
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    K = fs.getNode("camera_matrix").mat()
    assert np.isclose(K[0, 0], result.cameras["z"].intrinsics.fx)
    assert np.allclose(fs.getNode("R_cam_to_body").mat(), result.cameras["z"].rotation_cam_to_body)
    assert fs.getNode("image_width").real() == 1280
    chain = kalibr_camchain(result, _sizes(paper_dataset))
    assert chain.count("camera_model: pinhole") == 3 and "T_cn_cnm1" in chain


def test_cli_solve_writes_result_and_exports(rendered_capture, tmp_path):
    out = tmp_path / "out"
    run = CliRunner().invoke(app, ["solve", str(rendered_capture("paper", 1)), "--out", str(out)])
    assert run.exit_code == 0, run.output
    result = load_result(out / "result.json")
    assert result.method == "joint" and set(result.cameras) == {"x", "y", "z"}
    assert (out / "camera-x.yml").exists() and (out / "camchain.yaml").exists()
    assert "camera y" in run.output and "±" in run.output
    assert json.loads((out / "result.json").read_text())["dataset"]["sha256"]


def test_cli_solve_refuses_with_the_reason(rendered_capture, tmp_path):
    ds = tmp_path / "bad"
    src = rendered_capture("paper", 1)
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["frames"] = [f for f in manifest["frames"] if not (f["camera"] == "y" and f["kind"] == "turntable")]
    shutil.copytree(src / "images", ds / "images", copy_function=os.link)
    (ds / "manifest.json").write_text(json.dumps(manifest))
    run = CliRunner().invoke(app, ["solve", str(ds), "--out", str(tmp_path / "o")])
    assert run.exit_code == 1
    assert "refused" in run.output and "camera 'y'" in run.output


def test_corrupt_image_is_rejected_and_the_solve_goes_on(rendered_capture, tmp_path):
    src = rendered_capture("paper", 1)
    ds = tmp_path / "corrupt"
    manifest = json.loads((src / "manifest.json").read_text())
    shutil.copytree(src / "images", ds / "images", copy_function=os.link)
    victim = ds / "images" / "z" / "z-free-03.png"
    victim.unlink()
    victim.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    (ds / "manifest.json").write_text(json.dumps(manifest))
    dataset = load_dataset(ds)
    detected = detect_dataset(dataset)
    assert "z-free-03" in detected.rejected and "sha256" in detected.rejected["z-free-03"]
    result, _ = solve_joint_dataset(dataset, detected)
    assert set(result.cameras) == {"x", "y", "z"}


def test_rotation_errors_are_not_rounded_away():
    tiny = np.array([1e-9, -2e-9, 3e-9])
    from solver.frames import rotvec_to_matrix
    assert np.allclose(matrix_to_rotvec(rotvec_to_matrix(tiny)), tiny, rtol=1e-6, atol=0)
