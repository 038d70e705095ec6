"""Navigation that is never confidently wrong (issue 13): a prior with an uncertainty, a gate, ambiguity, the
attitude bound, a false blob, and the strict JSON contract of ``mfns navigate --json``.

Renders of scenario ``paper-navigation`` (Table 4's ten beacons, truly at the listed positions plus
their 0.3963 mm survey error), made once for the module: heading 20° and 40° see three beacons (one
per camera), 30° sees four. Truth: O_b = (0, 0, 0), C_w^b with Euler 2-1-3 (0, 0, ψ). Before this
issue, a prior 3° or 8° off at 20° returned a pose 57° from the truth with an exact fit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from simulators.render import Renderer
from simulators.scene import load_scenario
from solver.beacons import detect_blobs
from solver.dataset import encode_png, to_json
from solver.frames import rotation_error_body_deg
from solver.navigation import (
    PRIOR_GATE_SIGMA, BeaconMap, NavigationRefused, Pose, Rig, beacons_csv, navigate, prior_covariance,
    prior_distance, visible_beacons,
)

HEADINGS = (20.0, 30.0, 40.0)


@pytest.fixture(scope="module")
def station():
    """Scenario, rig, listed and true beacons, and the detected blobs and images per heading (rendered once)."""
    sc = load_scenario("paper-navigation")
    rig = Rig.from_result(sc.truth_result())
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    true = sc.true_beacons_w(11)
    renderer = Renderer(sc)
    rng = np.random.default_rng(0)
    images, blobs = {}, {}
    for psi in HEADINGS:
        images[psi] = {cid: renderer.render(cid, *sc.navigation_camera_pose(cid, psi), rng, beacons_w=true)
                       for cid in rig.ids}
        blobs[psi] = {cid: np.array([b.uv for b in detect_blobs(img)]).reshape(-1, 2)
                      for cid, img in images[psi].items()}
    return sc, rig, listed, true, images, blobs


def truth(psi: float) -> Pose:
    return Pose.from_euler([0.0, 0.0, psi], [0.0, 0.0, 0.0])


def true_ids(station, psi: float) -> dict[str, set[str]]:
    _, rig, listed, true, _, _ = station
    tmap = BeaconMap(listed.ids, true, listed.sigma_mm)
    return {k: set(v) for k, v in visible_beacons(rig, tmap, truth(psi)).items()}


def assert_right(station, r, psi: float) -> None:
    """The right beacons, and the pose within 4σ (as reported) of the truth per component."""
    assert r.source == "beacons"
    assert {k: set(v) for k, v in r.beacons.items() if v} == {k: v for k, v in true_ids(station, psi).items() if v}
    rot = rotation_error_body_deg(r.pose.C_w_b, truth(psi).C_w_b)
    assert np.all(np.abs(rot) < 4 * r.sigma_rotation_deg), (rot, r.sigma_rotation_deg)
    assert np.all(np.abs(r.position_mm) < 4 * r.sigma_position_mm), (r.position_mm, r.sigma_position_mm)


def angle_deg(a: Pose, b: Pose) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.C_w_b @ b.C_w_b.T) - 1) / 2, -1, 1))))


# --- the prior ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("offset_deg", [3.0, -3.0, 8.0, -8.0])
def test_a_prior_3_or_8_degrees_off_gives_the_right_pose_with_three_beacons(station, offset_deg):
    _, rig, listed, _, _, blobs = station
    psi = 20.0
    assert {k: len(v) for k, v in blobs[psi].items()} == {"x": 1, "y": 1, "z": 1}
    r = navigate(blobs[psi], rig, listed, prior=truth(psi + offset_deg), fallback_to_prior=False)
    assert_right(station, r, psi)


def test_a_prior_off_in_position_and_heading_gives_the_right_pose_with_four_beacons(station):
    _, rig, listed, _, _, blobs = station
    psi = 30.0
    r = navigate(blobs[psi], rig, listed, prior=Pose.from_euler([1.0, -1.0, psi - 8.0], [40.0, -30.0, 20.0]),
                 fallback_to_prior=False)
    assert_right(station, r, psi)


def test_a_prior_30_degrees_off_with_three_beacons_is_refused_never_the_pose_beyond_the_gate(station):
    _, rig, listed, _, _, blobs = station
    psi = 40.0
    prior = truth(psi + 30.0)
    with pytest.raises(NavigationRefused) as info:
        navigate(blobs[psi], rig, listed, prior=prior, fallback_to_prior=False)
    assert info.value.reason == "prior_mismatch" and "prior" in str(info.value)
    # the truth is 6σ of the default prior away: the nearest pose that explains the blobs is named, not returned
    assert all(p["prior_sigma"] > PRIOR_GATE_SIGMA for p in info.value.details["poses"])
    # whatever a capture gives, a pose returned is within the gate of the prior
    for h in HEADINGS:
        try:
            r = navigate(blobs[h], rig, listed, prior=truth(h + 30.0), fallback_to_prior=False)
        except NavigationRefused as exc:
            assert exc.reason in ("prior_mismatch", "ambiguous")
            continue
        assert prior_distance(r.pose, truth(h + 30.0), prior_covariance(), r.covariance) <= PRIOR_GATE_SIGMA
        assert angle_deg(r.pose, truth(h + 30.0)) < 25.0


def test_a_wider_prior_accepts_what_a_narrow_one_refuses(station):
    _, rig, listed, _, _, blobs = station
    psi = 30.0                       # four beacons: the blobs alone decide, the prior only gates
    prior = truth(psi + 30.0)
    with pytest.raises(NavigationRefused) as info:
        navigate(blobs[psi], rig, listed, prior=prior, fallback_to_prior=False)
    assert info.value.reason == "prior_mismatch"
    r = navigate(blobs[psi], rig, listed, prior=prior, prior_sigma_deg=15.0, fallback_to_prior=False)
    assert_right(station, r, psi)


def test_two_poses_inside_a_wide_prior_are_refused_as_ambiguous_naming_both(station):
    _, rig, listed, _, _, blobs = station
    psi = 20.0
    with pytest.raises(NavigationRefused) as info:
        navigate(blobs[psi], rig, listed, prior=truth(psi), prior_sigma_deg=60.0, prior_sigma_mm=500.0,
                 fallback_to_prior=False)
    exc = info.value
    assert exc.reason == "ambiguous" and len(exc.details["poses"]) == 2
    a, b = exc.details["poses"]
    assert a["beacons"] != b["beacons"] and str(exc).count("with beacons") == 2


# --- a false blob, the attitude bound --------------------------------------------------------------

@pytest.mark.parametrize("use_prior", [True, False])
def test_a_false_blob_with_four_beacons_is_found_and_rejected(station, use_prior):
    _, rig, listed, _, _, blobs = station
    psi = 30.0
    assert sum(len(v) for v in blobs[psi].values()) == 4
    for cid, where in (("y", [700.0, 400.0]), ("x", [200.0, 850.0])):   # a white board square, a reflection
        dirty = {k: v.copy() for k, v in blobs[psi].items()}
        dirty[cid] = np.vstack([dirty[cid], [where]])
        r = navigate(dirty, rig, listed, prior=truth(psi + 4.0) if use_prior else None, fallback_to_prior=False)
        assert_right(station, r, psi)
        flagged = [u["uv"] for u in r.unidentified] + [x["uv"] for x in r.rejected]
        assert flagged == [where]


def test_three_beacons_without_a_prior_stay_refused_unless_the_attitude_is_bounded(station):
    _, rig, listed, _, _, blobs = station
    psi = 20.0
    for tilt in (None, 10.0):          # within 10° of level, two candidates remain: still refused
        with pytest.raises(NavigationRefused) as info:
            navigate(blobs[psi], rig, listed, max_tilt_deg=tilt)
        assert info.value.reason == "ambiguous"
    r = navigate(blobs[psi], rig, listed, max_tilt_deg=3.0)     # one candidate within 3°
    assert r.matching == "search"
    assert_right(station, r, psi)


def test_four_beacons_without_a_prior_resolve_uniquely(station):
    _, rig, listed, _, _, blobs = station
    r = navigate(blobs[30.0], rig, listed)
    assert_right(station, r, 30.0)


# --- the JSON contract -----------------------------------------------------------------------------

def strict_loads(text: str) -> dict:
    def refuse(name: str) -> None:
        raise ValueError(f"non-finite number {name} in JSON")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def cli(station, tmp_path_factory):
    """A typer app with ``navigate`` and the files of the three headings' captures."""
    from cli.navigate_commands import register

    sc, rig, listed, _, images, _ = station
    app = typer.Typer()
    register(app)

    @app.callback()
    def _main() -> None:
        """test app"""

    folder = tmp_path_factory.mktemp("navigate-cli")
    (folder / "result.json").write_bytes(to_json(sc.truth_result()))
    (folder / "beacons.csv").write_text(beacons_csv(listed))
    frames = {}
    for psi, per_camera in images.items():
        frames[psi] = []
        for cid, img in per_camera.items():
            path = folder / f"{cid}-{psi:g}.png"
            path.write_bytes(encode_png(img))
            frames[psi] += ["--frame", f"{cid}={path}"]
    base = ["navigate", "--result", str(folder / "result.json"), "--beacons", str(folder / "beacons.csv")]
    return app, base, frames, folder


def test_json_of_a_fix_and_of_an_echoed_prior_is_strict(station, cli):
    app, base, frames, _ = cli
    run = CliRunner().invoke
    fix = run(app, base + frames[20.0] + ["--prior-euler", "0,0,28", "--json"])
    assert fix.exit_code == 0, fix.output
    doc = strict_loads(fix.stdout)
    assert doc["source"] == "beacons" and doc["euler_213_deg"][2] == pytest.approx(20.0, abs=0.5)
    assert {k: set(v) for k, v in doc["beacons"].items() if v} == {k: v for k, v in true_ids(station, 20.0).items() if v}
    # one camera only: one blob, the prior comes back, marked, with null σ and RMS (never NaN)
    one = [a for a in frames[20.0] if a.startswith("z=") or a == "--frame"][-2:]
    echo = run(app, base + one + ["--prior-euler", "0,0,20", "--json"])
    assert echo.exit_code == 0, echo.output
    doc = strict_loads(echo.stdout)
    assert doc["source"] == "prior" and doc["rms_px"] is None
    assert all(v is None for s in doc["sigma"].values() for v in s)
    assert "NaN" not in echo.output and "not from beacons" in echo.stderr


def test_refusals_exit_3_with_the_reason_on_stderr(cli):
    app, base, frames, _ = cli
    run = CliRunner().invoke
    amb = run(app, base + frames[20.0] + ["--json"])
    assert amb.exit_code == 3 and amb.stdout == "" and "ambiguous" in amb.stderr
    tilt = run(app, base + frames[20.0] + ["--json", "--max-tilt-deg", "3"])
    assert tilt.exit_code == 0 and strict_loads(tilt.stdout)["source"] == "beacons"
    off = run(app, base + frames[40.0] + ["--prior-euler", "0,0,70", "--json"])
    assert off.exit_code == 3 and "prior mismatch" in off.stderr
    wide = run(app, base + frames[30.0] + ["--prior-euler", "0,0,60", "--prior-sigma-deg", "15", "--json"])
    assert wide.exit_code == 0 and strict_loads(wide.stdout)["euler_213_deg"][2] == pytest.approx(30.0, abs=0.5)
    helptext = run(app, ["navigate", "--help"]).output
    for word in ("--prior-sigma-deg", "--prior-sigma-mm", "--max-tilt-deg", "Exit status", "null"):
        assert word in helptext


@pytest.mark.parametrize("content, row, what", [
    (b"id,x_mm,y_mm,z_mm\nA,1,2,3\nB,1,2,3,9\n", 3, "fields"),
    (b"id,x_mm,y_mm\nA,1,2\n", 1, "missing"),
    (b"id,x_mm,y_mm,z_mm,colour\nA,1,2,3,red\n", 1, "unknown"),
    (b"id,x_mm,y_mm,z_mm\nA,1,2,3\nB,1,two,3\n", 3, "not a number"),
    (b"id,x_mm,y_mm,z_mm\nA,1,2,inf\n", 2, "finite"),
    (b"id,x_mm,y_mm,z_mm\nA,1,2,3\nA,4,5,6\n", 3, "repeated"),
    (b"id,x_mm,y_mm,z_mm\nA,1,2,3\n\x89PNG\r\n\x1a\n\xff\xfe\x00", 3, "UTF-8"),
])
def test_a_bad_beacons_csv_is_one_line_naming_file_and_row(cli, content, row, what):
    app, base, frames, folder = cli
    bad = folder / "bad.csv"
    bad.write_bytes(content)
    args = ["navigate", "--result", base[2], "--beacons", str(bad)] + frames[30.0] + ["--json"]
    out = CliRunner().invoke(app, args)
    assert out.exit_code == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and f"row {row}" in lines[0] and what in lines[0], out.stderr
    assert "Traceback" not in out.output


# --- a full calibration covariance ------------------------------------------------------------------

def test_a_full_calibration_covariance_matches_the_diagonal_path_and_carries_cross_terms(station):
    from solver.dataset import CameraSigma
    from solver.navigation import diagonal_calibration_covariance, predicted_covariance

    sc, _, listed, _, _, blobs = station
    doc = sc.truth_result()
    for c in doc.cameras.values():
        c.sigma = CameraSigma(rotation_body_deg=(0.02, 0.02, 0.02), position_in_body_mm=(0.3, 0.3, 0.3))
    rig = Rig.from_result(doc)
    visible = {"x": ["7"], "y": ["5", "4"], "z": ["9"]}
    pose = truth(30.0)
    diag = predicted_covariance(rig, listed, pose, visible, include_calibration=True)
    for extr in (False, True):
        full = diagonal_calibration_covariance(rig, extrinsics_only=extr)
        assert full.shape == ((18, 18) if extr else (45, 45))
        same = predicted_covariance(rig, listed, pose, visible, include_calibration=True, calibration_covariance=full)
        np.testing.assert_allclose(same, diag, rtol=1e-9)
    # the three cameras' rotation about body Z fully correlated: a common turn of the rig, which the pose
    # absorbs whole, so the heading's σ grows beyond the independent case's (where it partly averages out)
    full = diagonal_calibration_covariance(rig, extrinsics_only=True)
    z = [6 * k + 2 for k in range(3)]
    full[np.ix_(z, z)] = np.radians(0.02) ** 2
    corr = predicted_covariance(rig, listed, pose, visible, include_calibration=True, calibration_covariance=full)
    assert corr[2, 2] > diag[2, 2] and np.sqrt(corr[2, 2]) >= np.radians(0.02)
    # and the solver takes it from a rendered capture, refusing a covariance of the wrong size
    r_diag = navigate(blobs[30.0], rig, listed)
    r_full = navigate(blobs[30.0], rig, listed, calibration_covariance=full)
    np.testing.assert_allclose(r_full.pose.r_wb_w, r_diag.pose.r_wb_w, atol=0.5)
    assert r_full.sigma_rotation_deg[2] > r_diag.sigma_rotation_deg[2]
    with pytest.raises(ValueError, match="18 or 45"):
        navigate(blobs[30.0], rig, listed, calibration_covariance=np.eye(7))


def test_a_prior_far_off_with_four_beacons_is_refused_not_matched_to_three_of_them(station):
    _, rig, listed, _, _, blobs = station
    psi = 30.0
    for offset in (60.0, 120.0, 180.0):          # the truth far beyond the gate: the blobs must still say so
        try:
            r = navigate(blobs[psi], rig, listed, prior=truth(psi + offset), fallback_to_prior=False)
        except NavigationRefused as exc:
            assert exc.reason in ("prior_mismatch", "ambiguous")
            continue
        assert prior_distance(r.pose, truth(psi + offset), prior_covariance(), r.covariance) <= PRIOR_GATE_SIGMA
        assert r.n_beacons == 4 and not r.unidentified


# --- the navigation step -----------------------------------------------------------------------------

def test_the_step_follows_the_previous_pose_turned_by_the_reading_and_checks_its_prior_sigma(station, tmp_path):
    import asyncio

    from procedures.engine import StepFailed
    from procedures.navigation_step import NavigationTurn
    from test_navigation import _FakeCtx, _FakeDevices

    sc, rig, listed, true, _, _ = station
    (tmp_path / "result.json").write_bytes(to_json(sc.truth_result()))
    (tmp_path / "beacons.csv").write_text(beacons_csv(listed))
    devices = _FakeDevices((sc, rig, listed, true, Renderer(sc)))
    config = {"beacons": "beacons.csv", "board_removed": True, "headings_deg": [30.0, 40.0, 20.0], "prior": "previous"}
    ctx = _FakeCtx(devices, tmp_path, {"navigation": config})
    out = asyncio.run(NavigationTurn().run(ctx))
    # 30°: four beacons, no prior yet (the search); 40° and 20°: the last pose turned by +10° and -20°
    assert out["poses"] == 3, out
    rows = {r["heading_deg"]: r for r in json.loads((tmp_path / "navigation.json").read_text())["headings"]}
    for psi in (30.0, 40.0, 20.0):
        assert rows[psi]["source"] == "beacons" and abs(rows[psi]["error"]["psi_deg"]) < 0.5
        assert {k: set(v) for k, v in rows[psi]["beacons"].items() if v} == {
            k: v for k, v in true_ids(station, psi).items() if v}
    bad = _FakeCtx(devices, tmp_path, {"navigation": {**config, "prior_sigma_deg": -1}})
    with pytest.raises(StepFailed, match="prior"):
        asyncio.run(NavigationTurn().run(bad))
