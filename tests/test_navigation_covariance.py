"""`mfns navigate` reads the calibration's full covariance (covariance.json beside result.json,
docs/FORMATS.md) and carries its cross-camera terms into the pose's σ; a bad sidecar is one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from simulators.render import Renderer
from simulators.scene import load_scenario
from solver.dataset import encode_png, to_json
from solver.navigation import BeaconMap, Rig, beacons_csv, calibration_covariance_from
from solver.uncertainty import COVARIANCE_FORMAT, Covariance, parse_covariance

PSI_DEG = 30.0


def sidecar(rig: Rig, common_yaw_deg: float) -> dict:
    """A covariance.json whose poses carry the rig's own 1σ, plus a rotation about Z_b of
    ``common_yaw_deg`` (1σ) shared by every camera: what an uncertain C_t^w yaw leaves behind."""
    names, units, sig = [], [], []
    for cid in rig.ids:
        s = rig.cameras[cid].sigma  # fx..k3, rotation about the body axes (deg), position (mm)
        for n, v in zip(Covariance.pose_names(cid), s[9:15]):
            names.append(n)
            units.append("deg" if ".C_k^b." in n else "mm")
            sig.append(v)
    M = np.diag(np.square(sig))
    z = [i for i, n in enumerate(names) if n.endswith("C_k^b.Z_b")]
    M[np.ix_(z, z)] += common_yaw_deg ** 2
    return {"format": COVARIANCE_FORMAT, "cameras": rig.ids,
            "parameters": [{"name": n, "unit": u} for n, u in zip(names, units)], "covariance": M.tolist()}


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    sc = load_scenario("paper-navigation")
    rig = Rig.from_result(sc.truth_result())
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    folder = tmp_path_factory.mktemp("nav-cov")
    (folder / "result.json").write_bytes(to_json(sc.truth_result()))
    (folder / "beacons.csv").write_text(beacons_csv(listed))
    renderer, rng = Renderer(sc), np.random.default_rng(3)
    frames = []
    for cid in rig.ids:
        img = renderer.render(cid, *sc.navigation_camera_pose(cid, PSI_DEG), rng, beacons_w=sc.true_beacons_w(11))
        (folder / f"{cid}.png").write_bytes(encode_png(img))
        frames += ["--frame", f"{cid}={folder / f'{cid}.png'}"]
    args = ["navigate", "--result", str(folder / "result.json"), "--beacons", str(folder / "beacons.csv"), *frames,
            "--prior-euler", f"0,0,{PSI_DEG + 2.0}", "--json"]
    return folder, rig, args


def invoke(args: list[str]):
    from cli.navigate_commands import register

    app = typer.Typer()
    register(app)

    @app.callback()
    def _main() -> None:
        """test app"""

    return CliRunner().invoke(app, args)


def test_the_sidecar_is_read_in_rig_order_in_radians(capture):
    _, rig, _ = capture
    cov = parse_covariance(sidecar(rig, 0.1))
    M = calibration_covariance_from(cov, list(reversed(rig.ids)))
    last = rig.ids[-1]
    assert M.shape == (6 * len(rig.ids), 6 * len(rig.ids))
    assert M[2, 2] == pytest.approx(np.radians(np.hypot(rig.cameras[last].sigma[11], 0.1)) ** 2)
    assert M[2, 8] == pytest.approx(np.radians(0.1) ** 2)  # the shared yaw between two cameras


def test_navigate_takes_cross_camera_terms_from_the_sidecar_beside_the_result(capture):
    folder, rig, args = capture
    alone = invoke(args)
    assert alone.exit_code == 0, alone.output
    (folder / "covariance.json").write_text(json.dumps(sidecar(rig, 0.5)))
    try:
        shared = invoke(args)
        assert shared.exit_code == 0, shared.output
        a, b = json.loads(alone.stdout), json.loads(shared.stdout)
        # a yaw common to every camera cannot be averaged out over cameras: the heading's σ takes most of it
        # (measured 0.44° of the 0.5°: the cameras' lever arms about O_b tell a little of it from a body turn),
        # while independent camera errors average down (0.039°)
        assert b["sigma"]["rotation_deg"][2] > 0.4 > 0.1 > a["sigma"]["rotation_deg"][2]
        assert b["euler_213_deg"][2] == pytest.approx(PSI_DEG, abs=0.5)
        ignored = invoke(args + ["--no-calibration-sigma"])
        assert json.loads(ignored.stdout)["sigma"]["rotation_deg"][2] < 0.1  # --no-calibration-sigma: the file is not read
        (folder / "covariance.json").write_text('{"format": "mfns-covariance/1", "parameters": []}')
        bad = invoke(args)
        assert bad.exit_code == 2 and bad.output.count("\n") == 1 and "covariance.json" in bad.output, bad.output
    finally:
        (folder / "covariance.json").unlink(missing_ok=True)
