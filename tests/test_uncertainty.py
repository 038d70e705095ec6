"""Full covariance, its sidecar, and the projection uncertainty (solver/uncertainty.py).

Real data: OpenCV's left camera set (../shared/data/opencv-left). Simulated: the rendered paper
capture solved by ``mfns solve``, whose covariance.json must agree with result.json's σ.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from solver.dataset import CheckerboardSpec, load_result
from solver.detection import detect_many
from solver.intrinsics import calibrate_intrinsics, intrinsics_covariance
from solver.uncertainty import (
    CovarianceError, load_covariance, mean_frames_projection_uncertainty, parse_covariance, rays,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OPENCV_LEFT = sorted((DATA / "opencv-left").glob("left*.jpg"))
assert len(OPENCV_LEFT) == 13, f"expected 13 opencv-left images in {DATA / 'opencv-left'}"


@pytest.fixture(scope="module")
def left_views():
    spec = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0)
    dets = detect_many([(p.name, (lambda p=p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))) for p in OPENCV_LEFT], spec)
    return {n: (d.object_points, d.image_points) for n, d in dets.items() if d.ok}


@pytest.fixture(scope="module")
def solved(rendered_capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("solve")
    run = CliRunner().invoke(app, ["solve", str(rendered_capture("paper", 1)), "--out", str(out)])
    assert run.exit_code == 0, run.output
    assert "covariance.json" in run.output
    return out


def test_full_covariance_of_zhang_matches_opencvs_sigma(left_views):
    """Our covariance (σ² (JᵀJ)⁻¹ over intrinsics and every view's pose) has OpenCV's σ on its diagonal."""
    for kwargs in ({}, {"fix_aspect_ratio": True}, {"fix_k3": True, "zero_tangent": True}):
        r = calibrate_intrinsics(left_views, (640, 480), **kwargs)
        cov, names = intrinsics_covariance(r, left_views)
        assert cov.shape == (9 + 6 * len(names),) * 2 and np.allclose(cov, cov.T)
        mine = np.sqrt(np.diag(cov)[:9])
        for n, key in enumerate(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")):
            if r.sigma[key] is None:
                assert mine[n] == 0.0, key                   # fixed: not a parameter
            else:
                assert mine[n] == pytest.approx(r.sigma[key], rel=2e-3), (kwargs, key)
        if kwargs.get("fix_aspect_ratio"):                   # fx = a·fy: perfectly correlated
            assert cov[0, 1] == pytest.approx(np.sqrt(cov[0, 0] * cov[1, 1]), rel=1e-6)


def test_rays_invert_the_distortion_model(left_views):
    r = calibrate_intrinsics(left_views, (640, 480))
    intr = np.r_[r.fx, r.fy, r.cx, r.cy, r.dist]
    q = np.array([[0.0, 0.0], [320.0, 240.0], [639.0, 479.0], [600.0, 30.0]])
    xn = rays(intr, q)
    back, _ = cv2.projectPoints(np.column_stack([xn, np.ones(4)]), np.zeros(3), np.zeros(3), r.K, r.dist)
    np.testing.assert_allclose(back.reshape(-1, 2), q, atol=1e-6)


def _poses(v):
    rvec = np.array([0.5 * np.sin(v), 0.5 * np.cos(1.3 * v), 0.2 * np.sin(2.1 * v)])
    tvec = np.array([-100.0 + 12.0 * (v % 4), -60.0 + 15.0 * (v % 3), 420.0 + 15.0 * v])
    return rvec, tvec


def _synthetic_views(rng, K, dist, noise_px):
    """12 views of a 9x6, 25 mm board from a known camera, corners with Gaussian noise."""
    obj = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0).object_points()
    views = {}
    for v in range(12):
        img, _ = cv2.projectPoints(obj, *_poses(v), K, dist)
        views[f"v{v}"] = (obj, img.reshape(-1, 2) + rng.normal(0.0, noise_px, (len(obj), 2)))
    return views


def test_projection_uncertainty_predicts_the_projection_error_against_the_truth():
    """A synthetic camera calibrated from noisy corners: the point seen at each grid pixel (depth
    500 mm under the estimate) is carried through the estimated board poses into the boards, back
    through the true poses, averaged, and projected with the true camera (the mean-frames
    reference): where the boards were, that error is about the predicted 1σ; outside, σ grows."""
    K = np.array([[800.0, 0, 322.0], [0, 800.0, 238.0], [0, 0, 1]])
    dist = np.array([-0.2, 0.1, 0.0, 0.0, 0.0])
    from solver.model import rodrigues

    ratios = []
    for seed in (11, 12, 13):
        views = _synthetic_views(np.random.default_rng(seed), K, dist, 0.3)
        r = calibrate_intrinsics(views, (640, 480))
        cov, names = intrinsics_covariance(r, views)
        pu = mean_frames_projection_uncertainty(np.r_[r.fx, r.fy, r.cx, r.cy, r.dist],
                                                [r.rvecs[n] for n in names], [r.tvecs[n] for n in names], cov,
                                                640, 480, 500.0, [views[n][1] for n in names])
        assert pu.observed.sum() > 20 and (~pu.observed).sum() > 10
        gx, gy = np.meshgrid(pu.grid_x_px, pu.grid_y_px)
        q = np.column_stack([gx.ravel(), gy.ravel()])
        p_cam = np.column_stack([rays(np.r_[r.fx, r.fy, r.cx, r.cy, r.dist], q) * 500.0, np.full(len(q), 500.0)])
        p_true = np.zeros_like(p_cam)
        for n in names:
            R_est, t_est = rodrigues(r.rvecs[n]), r.tvecs[n]
            rvec, tvec = _poses(int(n[1:]))
            p_true += (p_cam - t_est) @ R_est @ rodrigues(rvec).T + tvec
        q_true, _ = cv2.projectPoints(p_true / len(names), np.zeros(3), np.zeros(3), K, dist)
        err = np.linalg.norm(q_true.reshape(-1, 2) - q, axis=1).reshape(pu.sigma_px.shape)
        inside = pu.observed
        ratios.append(np.mean(err[inside] ** 2) / np.mean(pu.sigma_px[inside] ** 2))
        assert np.median(pu.sigma_px[~inside]) > np.median(pu.sigma_px[inside])
    ratio = float(np.sqrt(np.mean(ratios)))
    # three draws: a loose band; holding the point fixed in the camera frame instead is off by ~40x
    print(f"RMS(err) / RMS(σ) where the boards were: {ratio:.2f}")
    assert 0.4 < ratio < 2.0, ratio


def test_cli_intrinsics_json_has_covariance_and_projection_uncertainty():
    args = ["intrinsics", *map(str, OPENCV_LEFT), "--board", "9x6", "--square", "25", "--json",
            "--valid-threshold", "0.2"]
    run = CliRunner().invoke(app, args)
    assert run.exit_code == 0, run.output
    out = json.loads(run.stdout)
    cov = np.array(out["covariance"]["matrix"])
    assert out["covariance"]["parameters"] == ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
    np.testing.assert_allclose(np.sqrt(np.diag(cov))[:4], [out["sigma"][k] for k in ("fx", "fy", "cx", "cy")], rtol=2e-3)
    pu = out["projection_uncertainty"]
    sigma, observed, valid = np.array(pu["sigma_px"]), np.array(pu["observed"]), np.array(pu["valid"])
    assert sigma.shape == observed.shape == valid.shape == (len(pu["grid_y_px"]), len(pu["grid_x_px"]))
    assert pu["threshold_px"] == 0.2 and np.array_equal(valid, sigma <= 0.2)
    assert 250 < pu["distance_mm"] < 400                    # the boards' median depth (25 mm squares)
    assert pu["max_observed_px"] < 0.2 < pu["max_px"]       # honest where the boards were, not at the corners
    assert 0.3 < pu["valid_fraction"] < 1.0


def test_mfns_solve_writes_a_covariance_that_agrees_with_result_json(solved):
    result = load_result(solved / "result.json")
    cov = load_covariance(solved / "covariance.json")
    assert cov.cameras == sorted(result.cameras)
    M = cov.matrix
    assert np.allclose(M, M.T) and np.linalg.eigvalsh(M).min() > -1e-12 * np.abs(M).max()
    for cid, cam in result.cameras.items():
        P = cov.camera_pose(cid)
        np.testing.assert_allclose(np.sqrt(np.diag(P)), np.r_[cam.sigma.rotation_body_deg, cam.sigma.position_in_body_mm],
                                   rtol=1e-9)
        np.testing.assert_allclose(np.sqrt(np.diag(cov.camera_block(cid))[:4]),
                                   [cam.sigma.fx, cam.sigma.fy, cam.sigma.cx, cam.sigma.cy], rtol=1e-9)
        rad = cov.camera_pose(cid, angles="rad")
        assert rad[0, 0] == pytest.approx(P[0, 0] * (np.pi / 180) ** 2)
        pu = cov.projection[cid]
        assert pu.observed.any() and pu.sigma_px[pu.observed].max() < pu.threshold_px
    assert cov.sigma("r_wt^w.x") == pytest.approx(result.turntable.sigma.origin_in_world_mm[0], rel=1e-9)
    # cameras share the turntable: their poses are correlated, and the full matrix says so
    X = cov.cross("x", "y")
    corr = X / np.sqrt(np.outer(np.diag(cov.camera_pose("x")), np.diag(cov.camera_pose("y"))))
    assert np.abs(corr).max() > 0.05
    assert cov.poses().shape == (18, 18)
    # each camera's corners weighed by their own σ, the pooled one between them
    doc = json.loads((solved / "covariance.json").read_text())
    per_camera = doc["corner_sigma_px_per_camera"]
    assert sorted(per_camera) == cov.cameras and all(v > 0 for v in per_camera.values())
    assert min(per_camera.values()) <= doc["corner_sigma_px"] <= max(per_camera.values())
    assert result.residuals.sigma_px == pytest.approx(doc["corner_sigma_px"], rel=1e-12)


def test_covariance_sidecar_refuses_what_it_cannot_trust(solved, tmp_path):
    good = json.loads((solved / "covariance.json").read_text())
    assert parse_covariance(good).matrix.shape == (len(good["parameters"]),) * 2
    bad = dict(good, covariance=[row[:-1] for row in good["covariance"]])
    with pytest.raises(CovarianceError, match="parameters are named"):
        parse_covariance(bad)
    skew = [list(r) for r in good["covariance"]]
    skew[0][1] += 1.0
    with pytest.raises(CovarianceError, match="symmetric"):
        parse_covariance(dict(good, covariance=skew))
    with pytest.raises(CovarianceError, match="not a mfns-covariance/1"):
        parse_covariance(dict(good, format="mfns-covariance/0"))
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(CovarianceError, match="c.json"):
        load_covariance(tmp_path / "c.json")
    with pytest.raises(CovarianceError, match="no parameter"):
        load_covariance(solved / "covariance.json").camera_pose("q")


def test_systematic_check_inflates_only_what_the_views_disagree_on(left_views):
    """Real images: OpenCV's left views disagree on cx beyond the corners' scatter (jackknife ratio
    2.5; view-clustered sandwich σ 2.5x the formal one, beyond the χ² test's 10 % limit), so cx's σ is inflated and the covariance with it (what moves with cx moves along, so the
    projection uncertainty where the boards were stays put); synthetic views with independent
    corner noise only are left alone."""
    plain = calibrate_intrinsics(left_views, (640, 480))
    checked = calibrate_intrinsics(left_views, (640, 480), systematic_check=True)
    assert checked.fx == plain.fx and checked.cx == plain.cx              # estimates unchanged
    assert checked.jackknife_ratios["cx"] > 2.0 and checked.sigma_scales["cx"] == checked.view_cluster_ratios["cx"] > 2.0
    assert checked.sigma["cx"] == pytest.approx(plain.sigma["cx"] * checked.sigma_scales["cx"], rel=1e-3)
    assert checked.sigma_scales["fx"] == 1.0 and checked.sigma["fx"] == pytest.approx(plain.sigma["fx"], rel=0.1)
    cov, names = intrinsics_covariance(checked, left_views)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)[:4]), [checked.sigma[k] for k in ("fx", "fy", "cx", "cy")], rtol=1e-6)
    assert np.linalg.eigvalsh(cov).min() > -1e-9 * np.abs(cov).max()

    def observed_median(r, c):
        pu = mean_frames_projection_uncertainty(np.r_[r.fx, r.fy, r.cx, r.cy, r.dist], [r.rvecs[n] for n in names],
                                                [r.tvecs[n] for n in names], c, 640, 480, 320.0,
                                                [left_views[n][1] for n in names])
        return float(np.median(pu.sigma_px[pu.observed]))

    assert observed_median(checked, cov) < 1.3 * observed_median(plain, intrinsics_covariance(plain, left_views)[0])
    K = np.array([[800.0, 0, 322.0], [0, 800.0, 238.0], [0, 0, 1]])
    views = _synthetic_views(np.random.default_rng(5), K, np.array([-0.2, 0.1, 0.0, 0.0, 0.0]), 0.3)
    synthetic = calibrate_intrinsics(views, (640, 480), systematic_check=True)
    assert all(f == 1.0 for f in synthetic.sigma_scales.values()), synthetic.jackknife_ratios


def test_budget_sensitivities_match_re_solving_with_a_scaled_board_and_a_moved_gauge(rendered_capture):
    """The budget's board-scale and gauge parts are linear sensitivities: re-solving the same corners
    with the board 1000 ppm larger, or the gauge h 1 mm higher, moves r_bk^b and r_wt^w as they say."""
    from dataclasses import replace

    from solver.dataset import Gauge, load_dataset
    from solver.pipeline import detect_dataset, solve_joint_dataset
    from solver.uncertainty import uncertainty_budget

    ds = load_dataset(rendered_capture("paper", 1))
    detected = detect_dataset(ds)
    base, solution = solve_joint_dataset(ds, detected)
    budget = {r["name"]: r["budget"] for r in uncertainty_budget(solution, board_scale_ppm=1000.0,
                                                                gauge_sigma_mm=1.0)["parameters"]}
    eps = 1e-3
    scaled = replace(detected, observations=[replace(f, object_points=f.object_points * (1 + eps))
                                             for f in detected.observations])
    bigger, _ = solve_joint_dataset(ds, scaled)
    h = ds.manifest.gauge.mount_height_mm
    moved_ds = replace(ds, manifest=ds.manifest.model_copy(update={"gauge": Gauge(mount_height_mm=h + 1.0)}))
    moved, _ = solve_joint_dataset(moved_ds, detected)
    for cid in base.cameras:
        d_scale = np.array(bigger.cameras[cid].position_in_body_mm) - base.cameras[cid].position_in_body_mm
        d_gauge = np.array(moved.cameras[cid].position_in_body_mm) - base.cameras[cid].position_in_body_mm
        predicted = np.array([budget[f"{cid}.r_bk^b.{a}"]["board_scale"] for a in "xyz"])
        np.testing.assert_allclose(np.abs(d_scale), predicted, atol=0.02 * np.abs(predicted).max() + 1e-4)
        np.testing.assert_allclose(d_gauge, [0.0, 0.0, -1.0], atol=2e-3)
        assert [budget[f"{cid}.r_bk^b.{a}"]["gauge_h"] for a in "xyz"] == [0.0, 0.0, 1.0]
    d_wt = np.array(bigger.turntable.origin_in_world_mm) - base.turntable.origin_in_world_mm
    np.testing.assert_allclose(np.abs(d_wt), [budget[f"r_wt^w.{a}"]["board_scale"] for a in "xyz"], rtol=0.02, atol=1e-3)


def test_cli_intrinsics_says_what_the_systematic_check_did():
    base = ["intrinsics", *map(str, OPENCV_LEFT), "--board", "9x6", "--square", "25"]
    checked = CliRunner().invoke(app, base)
    assert checked.exit_code == 0, checked.output
    assert "σ inflated by the view-clustered check" in checked.stdout and "cx x2." in checked.stdout
    assert "projection 1σ at" in checked.stdout and "valid-intrinsics region" in checked.stdout
    plain = CliRunner().invoke(app, [*base, "--no-systematic-check", "--json"])
    out = json.loads(plain.stdout)
    assert out["systematic_check"] == {"jackknife_ratios": None, "view_test_z": None, "view_cluster_ratios": None,
                                      "view_cluster_dof": None, "sigma_scales": None}
    checked_json = json.loads(CliRunner().invoke(app, [*base, "--json"]).stdout)
    assert checked_json["sigma"]["cx"] > 2 * out["sigma"]["cx"] and checked_json["cx"] == out["cx"]
