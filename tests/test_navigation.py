"""Navigation from LED beacons (solver/navigation.py, cli/navigate_commands.py) against the simulator's truth.

Scenario ``paper-navigation``: the body turns about Z_t; truth is O_b = (0, 0, 0) and
C_w^b with Euler 2-1-3 (0, 0, ψ). Beacons truly sit at the listed positions plus the survey
error (Scenario.true_beacons_w), the solver gets the listed ones.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from simulators.render import Renderer
from simulators.scene import load_scenario
from solver.beacons import detect_blobs
from solver.dataset import CameraSigma, encode_png, to_json
from solver.frames import R3, rotation_error_body_deg
from solver.navigation import (
    BeaconMap, NavigationRefused, Pose, Rig, beacons_csv, grunert_p3p, gls_fit, navigate, parse_beacons_csv,
    predicted_covariance, project_all, project_observations, visible_beacons,
)
from solver.navigation import Observations


@pytest.fixture(scope="module")
def station():
    sc = load_scenario("paper-navigation")
    rig = Rig.from_result(sc.truth_result())
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    true = sc.true_beacons_w(11)
    return sc, rig, listed, true, Renderer(sc)


def truth(psi: float) -> Pose:
    return Pose.from_euler([0.0, 0.0, psi], [0.0, 0.0, 0.0])


def render_blobs(station, psi: float, seed: int = 0) -> dict[str, np.ndarray]:
    sc, rig, _, true, renderer = station
    rng = np.random.default_rng(seed)
    out = {}
    for cid in rig.ids:
        img = renderer.render(cid, *sc.navigation_camera_pose(cid, psi), rng, beacons_w=true)
        out[cid] = np.array([b.uv for b in detect_blobs(img)]).reshape(-1, 2)
    return out


def true_ids(station, psi: float) -> dict[str, set[str]]:
    _, rig, listed, true, _ = station
    tmap = BeaconMap(listed.ids, true, listed.sigma_mm)
    return {k: set(v) for k, v in visible_beacons(rig, tmap, truth(psi)).items()}


def assert_within(result, psi: float, k: float = 4.0) -> None:
    """The pose error against the truth is within k σ per component (σ as the solver reports it)."""
    rot = rotation_error_body_deg(result.pose.C_w_b, truth(psi).C_w_b)
    assert np.all(np.abs(rot) < k * result.sigma_rotation_deg), (rot, result.sigma_rotation_deg)
    assert np.all(np.abs(result.position_mm) < k * result.sigma_position_mm), (result.position_mm,
                                                                              result.sigma_position_mm)


# --- model ---------------------------------------------------------------------------------

def test_projection_matches_opencv_and_its_jacobian_matches_finite_differences(station):
    _, rig, listed, _, _ = station
    pose = Pose.from_euler([3.0, -2.0, 40.0], [12.0, -7.0, 5.0])
    cams = list(rig.cameras.values())
    for k, rc in enumerate(cams):
        idx = np.full(len(listed), k)
        pr = project_observations(cams, idx, listed.positions_mm, pose)
        C_k_w, r_wk_w = pose.C_w_b.T @ rc.C_k_b, pose.r_wb_w + pose.C_w_b.T @ rc.r_bk_b
        uv, front = rc.camera.project_world(listed.positions_mm, C_k_w, r_wk_w)
        near = front & rc.camera.inside(uv, -200)
        np.testing.assert_allclose(pr.uv[near], uv[near], atol=1e-9)
        h = 1e-6
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            fd = (project_observations(cams, idx, listed.positions_mm, pose.perturbed(d)).uv
                  - project_observations(cams, idx, listed.positions_mm, pose.perturbed(-d)).uv) / (2 * h)
            np.testing.assert_allclose(pr.J_pose[near, :, j], fd[near], rtol=1e-5, atol=1e-4)


def test_grunert_p3p_recovers_a_central_pose():
    rng = np.random.default_rng(4)
    R_true = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))[0]
    t_true = np.array([10.0, -20.0, 30.0])
    P = rng.uniform(-300, 300, (1, 3, 3)) + np.array([0, 0, 800.0])
    Q = P[0] @ R_true.T + t_true
    f = (Q / np.linalg.norm(Q, axis=1, keepdims=True))[None]
    R, t, hyp = grunert_p3p(f, P)
    err = [np.abs(Ri - R_true).max() + np.abs(ti - t_true).max() / 1000 for Ri, ti in zip(R, t)]
    assert 1 <= len(hyp) <= 4 and min(err) < 1e-8


# --- rendered captures -----------------------------------------------------------------------

def test_three_beacons_split_over_three_cameras_with_a_prior(station):
    _, rig, listed, _, _ = station
    psi = 20.0
    blobs = render_blobs(station, psi)
    assert {k: len(v) for k, v in blobs.items()} == {"x": 1, "y": 1, "z": 1}
    r = navigate(blobs, rig, listed, prior=truth(psi + 1.0))
    assert r.source == "beacons" and r.matching == "prior" and r.n_beacons == 3
    assert {k: set(v) for k, v in r.beacons.items()} == true_ids(station, psi)
    assert r.euler_213_deg[2] == pytest.approx(psi, abs=0.2)
    assert_within(r, psi)
    assert r.rms_px < 0.05          # three beacons, six equations, six unknowns: an exact fit


def test_four_beacons_split_over_cameras_are_matched_without_a_prior(station):
    _, rig, listed, _, _ = station
    psi = 30.0
    blobs = render_blobs(station, psi)
    assert {k: len(v) for k, v in blobs.items()} == {"x": 1, "y": 2, "z": 1}
    r = navigate(blobs, rig, listed)
    assert r.matching == "search" and r.hypotheses > 100
    assert {k: set(v) for k, v in r.beacons.items()} == true_ids(station, psi)
    assert_within(r, psi)


def test_three_beacons_without_a_prior_are_reported_ambiguous_not_guessed(station):
    _, rig, listed, _, _ = station
    psi = 20.0
    with pytest.raises(NavigationRefused) as info:
        navigate(render_blobs(station, psi), rig, listed)
    assert info.value.reason == "ambiguous"
    poses = info.value.details["poses"]
    assert len(poses) == 2 and "prior" in str(info.value)


def test_below_three_beacons_is_refused_or_the_prior_is_returned_marked(station):
    _, rig, listed, _, _ = station
    psi = 0.0
    blobs = render_blobs(station, psi)
    assert sum(len(v) for v in blobs.values()) == 2
    with pytest.raises(NavigationRefused) as info:
        navigate(blobs, rig, listed, prior=truth(psi), fallback_to_prior=False)
    assert info.value.reason == "too_few" and "three beacons" in str(info.value)
    with pytest.raises(NavigationRefused):
        navigate(blobs, rig, listed)
    prior = truth(1.5)
    r = navigate(blobs, rig, listed, prior=prior)
    assert r.source == "prior" and np.allclose(r.pose.C_w_b, prior.C_w_b) and np.isnan(r.sigma_position_mm).all()
    assert r.to_json()["source"] == "prior"


# --- synthetic captures (exact projections of the true beacons plus centroid noise) ---------------

def dense_layout(rig: Rig, per_camera: int = 3, seed: int = 0) -> np.ndarray:
    """Beacons placed in every camera's view at the zero pose, 500..900 mm away (N, 3) mm."""
    rng = np.random.default_rng(seed)
    pts = []
    for rc in rig.cameras.values():
        for _ in range(per_camera):
            uv = rng.uniform([150, 150], [1130, 874])
            ray = np.r_[rc.camera.normalized_rays(uv[None])[0], 1.0]
            pts.append(rc.C_k_b @ (ray / np.linalg.norm(ray) * rng.uniform(500, 900)) + rc.r_bk_b)
    return np.array(pts)


def synthetic_blobs(rig: Rig, true: np.ndarray, pose: Pose, rng, sigma_px: float = 0.02) -> dict[str, np.ndarray]:
    out = {}
    tmap = BeaconMap.from_arrays(true)
    for cid, (uv, front) in project_all(rig, tmap, pose).items():
        ok = front & rig.cameras[cid].camera.inside(uv)
        out[cid] = uv[ok] + rng.normal(0, sigma_px, (int(ok.sum()), 2))
    return out


def test_a_wrong_beacon_is_rejected_a_missing_one_and_a_stray_blob_reported(station):
    _, rig, _, _, _ = station
    listed_pos = dense_layout(rig)
    rng = np.random.default_rng(1)
    true = listed_pos + rng.normal(0, 0.3963, listed_pos.shape)
    wrong = listed_pos.copy()
    wrong[4] += [25.0, -15.0, 10.0]                 # beacon "4" is not where the survey says
    listed = BeaconMap.from_arrays(wrong, 0.3963)
    pose = Pose.from_euler([1.0, -2.0, 5.0], [3.0, 2.0, -1.0])
    blobs = synthetic_blobs(rig, true, pose, rng)
    blobs["z"] = np.vstack([blobs["z"], [[640.0, 100.0]]])   # a reflection
    blobs["x"] = blobs["x"][1:]                                # beacon "0" is off
    for prior in (Pose.from_euler([1.2, -2.0, 5.3], [4.0, 2.0, -1.0]), Pose.from_euler([0, 0, 0], [0, 0, 0]), None):
        r = navigate(blobs, rig, listed, prior=prior)
        assert [x["beacon"] for x in r.rejected] == ["4"] and r.rejected[0]["mahalanobis"] > 4
        assert [x["beacon"] for x in r.missing] == ["0"]
        assert [x["camera"] for x in r.unidentified] == ["z"]
        assert r.n_beacons == 7
        rot = rotation_error_body_deg(r.pose.C_w_b, pose.C_w_b)
        assert np.all(np.abs(rot) < 4 * r.sigma_rotation_deg)
        assert np.all(np.abs(r.position_mm - pose.r_wb_w) < 4 * r.sigma_position_mm)


def test_reported_sigma_is_honest_over_beacon_error_draws(station):
    _, rig, _, _, _ = station
    listed_pos = dense_layout(rig, per_camera=1, seed=3)     # three beacons, one per camera
    pose = Pose.from_euler([0.5, 0.2, 2.0], [1.0, -1.0, 2.0])
    rng = np.random.default_rng(7)
    listed = BeaconMap.from_arrays(listed_pos, 0.3963)
    z = []
    for _ in range(150):
        true = listed_pos + rng.normal(0, 0.3963, listed_pos.shape)
        r = navigate(synthetic_blobs(rig, true, pose, rng, 0.05), rig, listed, prior=pose)
        rot = rotation_error_body_deg(r.pose.C_w_b, pose.C_w_b)
        z.append(np.r_[rot / r.sigma_rotation_deg, (r.position_mm - pose.r_wb_w) / r.sigma_position_mm])
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.75) & (rms < 1.3)), rms


def test_calibration_sigma_widens_the_pose_sigma(station):
    sc, rig, listed, _, _ = station
    doc = sc.truth_result()
    for c in doc.cameras.values():
        c.sigma = CameraSigma(rotation_body_deg=(0.02, 0.02, 0.02), position_in_body_mm=(0.3, 0.3, 0.3))
    rig_s = Rig.from_result(doc)
    visible = {"x": ["7"], "y": ["5", "4"], "z": ["9"]}
    base = predicted_covariance(rig, listed, truth(30.0), visible)
    wide = predicted_covariance(rig_s, listed, truth(30.0), visible, include_calibration=True)
    assert np.all(np.diag(wide) > np.diag(base))


def test_beacons_csv_round_trip_and_errors(tmp_path):
    text = "id,x_mm,y_mm,z_mm,sigma_mm\nA,1,2,3,0.5\nB,4,5,6,\n"
    m = parse_beacons_csv(text, default_sigma_mm=0.25)
    assert m.ids == ("A", "B") and m.sigma_mm.tolist() == [0.5, 0.25]
    assert parse_beacons_csv(beacons_csv(m)).positions_mm.tolist() == m.positions_mm.tolist()
    with pytest.raises(ValueError, match="header"):
        parse_beacons_csv("n,x,y,z\n1,2,3,4\n")
    with pytest.raises(ValueError, match="row 2"):
        parse_beacons_csv("id,x_mm,y_mm,z_mm\nA,1,two,3\n")


# --- CLI -------------------------------------------------------------------------------------

def test_cli_navigate_json_shape(station, tmp_path):
    from cli.navigate_commands import register

    sc, rig, listed, true, renderer = station
    app = typer.Typer()
    register(app)

    @app.callback()
    def _main() -> None:
        """test app"""

    (tmp_path / "result.json").write_bytes(to_json(sc.truth_result()))
    (tmp_path / "beacons.csv").write_text(beacons_csv(listed))
    rng = np.random.default_rng(0)
    psi = 30.0
    args = ["navigate", "--result", str(tmp_path / "result.json"), "--beacons", str(tmp_path / "beacons.csv")]
    for cid in rig.ids:
        img = renderer.render(cid, *sc.navigation_camera_pose(cid, psi), rng, beacons_w=true)
        (tmp_path / f"{cid}.png").write_bytes(encode_png(img))
        args += ["--frame", f"{cid}={tmp_path / f'{cid}.png'}"]
    out = CliRunner().invoke(app, args + ["--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert set(doc) == {"euler_213_deg", "position_mm", "sigma", "beacons", "rms_px", "source"}
    assert doc["source"] == "beacons"
    assert set(doc["sigma"]) == {"euler_213_deg", "rotation_deg", "position_mm"}
    assert all(len(doc[k]) == 3 for k in ("euler_213_deg", "position_mm"))
    assert all(len(v) == 3 for v in doc["sigma"].values())
    assert {k: set(v) for k, v in doc["beacons"].items()} == true_ids(station, psi)
    assert doc["euler_213_deg"][2] == pytest.approx(psi, abs=0.3)
    assert np.linalg.norm(doc["position_mm"]) < 3.0
    human = CliRunner().invoke(app, args)
    assert human.exit_code == 0 and "ψ" in human.output and "±" in human.output
    refused = CliRunner().invoke(app, args[:5] + ["--frame", f"z={tmp_path / 'z.png'}"])
    assert refused.exit_code == 3 and "three beacons" in refused.output


# --- the procedure step ------------------------------------------------------------------------

class _FakeTurntable:
    def __init__(self) -> None:
        self.main = 0.0

    async def move_to(self, main: float, aux: float) -> None:
        self.main = main

    async def read_position(self) -> tuple[float, float]:
        return self.main, 0.0


class _FakeDevices:
    """The beacons as the station's cameras see them at the turntable's angle (the renderer, no board)."""

    def __init__(self, station) -> None:
        self.sc, _, _, self.true, self.renderer = station
        self.turntable = _FakeTurntable()
        self.cameras = {c: None for c in ("x", "y", "z")}
        self.rng = np.random.default_rng(3)

    async def capture(self, cid: str):
        from types import SimpleNamespace
        C, r = self.sc.navigation_camera_pose(cid, self.turntable.main)
        return SimpleNamespace(image=self.renderer.render(cid, C, r, self.rng, beacons_w=self.true))


class _FakeStore:
    def __init__(self) -> None:
        self.recorded = []

    def frames(self, run_id):
        return list(self.recorded)

    def add_frame(self, run_id, frame) -> None:
        self.recorded.append(frame)


class _FakeCtx:
    def __init__(self, devices, folder, config) -> None:
        import logging
        self.devices, self.folder, self.config = devices, folder, config
        self.store, self.run_id, self.events = _FakeStore(), "run-1", []
        self.log = logging.getLogger("test")

    async def checkpoint(self) -> None:
        pass

    def emit(self, type, **payload) -> None:
        self.events.append((type, payload))

    def progress(self, done, total, message="") -> None:
        self.events.append(("progress", {"done": done, "total": total, "message": message}))


def test_navigation_step_reports_a_table5_over_headings_and_refuses_below_three(station, tmp_path):
    import asyncio

    from procedures.navigation_step import AXES, NavigationTurn

    sc, rig, listed, _, _ = station
    (tmp_path / "result.json").write_bytes(to_json(sc.truth_result()))
    (tmp_path / "beacons.csv").write_text(beacons_csv(listed))
    ctx = _FakeCtx(_FakeDevices(station), tmp_path, {"navigation": {"beacons": "beacons.csv", "board_removed": True,
                                                                     "headings_deg": [0.0, 20.0, 30.0]}})
    out = asyncio.run(NavigationTurn().run(ctx))
    assert out["poses"] == 2 and out["refused"] == 1 and out["refusals"] == {0.0: "too_few"}
    assert set(out["mean"]) == set(AXES) == set(out["sd"])
    doc = json.loads((tmp_path / "navigation.json").read_text())
    rows = {r["heading_deg"]: r for r in doc["headings"]}
    for psi in (20.0, 30.0):
        r = rows[psi]
        assert {k: set(v) for k, v in r["beacons"].items()} == true_ids(station, psi)
        err = np.array([r["error"][a] for a in AXES])
        sig = np.r_[r["sigma"]["euler_213_deg"], r["sigma"]["position_mm"]]
        assert np.all(np.abs(err) < 4 * sig)
    errs = np.array([[rows[p]["error"][a] for a in AXES] for p in (20.0, 30.0)])
    np.testing.assert_allclose([out["mean"][a] for a in AXES], errs.mean(axis=0))
    assert len(ctx.store.recorded) == 9 and all(f.kind == "navigation" for f in ctx.store.recorded)
    # a resumed run reuses the recorded frames and gets the same poses
    again = asyncio.run(NavigationTurn().run(ctx))
    assert len(ctx.store.recorded) == 9 and again["mean"] == out["mean"]
