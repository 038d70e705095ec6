"""The results page's views of a finished calibration: the residuals (the fit's, as result.json,
and the re-prediction from the recorded readings, each labelled) and what an export cannot hold."""

from __future__ import annotations

import numpy as np
import pytest

from service.residuals import FIT_LABEL, REPREDICTION_LABEL, run_residuals
from solver.dataset import load_dataset, to_json, write_atomic
from solver.exports import k3_corner_shift_px, kalibr_camchain, kalibr_losses
from solver.pipeline import solve_dataset


@pytest.fixture(scope="module")
def solved_run(rendered_capture, tmp_path_factory):
    """A run folder as the CPC sequence leaves it: dataset/ (the rendered paper capture) and result.json."""
    folder = tmp_path_factory.mktemp("run")
    (folder / "dataset").symlink_to(rendered_capture("paper", 1), target_is_directory=True)
    result = solve_dataset(load_dataset(folder / "dataset"), "joint")
    write_atomic(folder / "result.json", to_json(result))
    return folder, result


def test_the_fit_residuals_agree_with_the_result_and_the_reprediction_is_labelled_apart(solved_run):
    folder, result = solved_run
    r = run_residuals(folder)
    fit, re = r["fit"], r["reprediction"]
    assert fit["label"] == FIT_LABEL and re["label"] == REPREDICTION_LABEL and r["vectors_of"] == "reprediction"
    # the fit: exactly result.json's figures, per frame and per camera (the table's)
    assert fit["rms_px"] == result.residuals.rms_px
    assert {k: v["rms_px"] for k, v in fit["per_frame"].items()} == pytest.approx(result.residuals.per_frame, abs=0)
    assert fit["per_camera"] == {cid: c.intrinsics.rms_px for cid, c in result.cameras.items()}
    assert r["per_frame"] == fit["per_frame"] and r["per_camera"] == fit["per_camera"]
    # the per-camera fit is the RMS of that camera's per-frame fit figures
    for cid, rms in fit["per_camera"].items():
        mine = [v["rms_px"] for v in fit["per_frame"].values() if v["camera"] == cid]
        assert np.sqrt(np.mean(np.square(mine))) == pytest.approx(rms, rel=1e-9)
    # the re-prediction covers the turntable frames only, and its vectors are what it says
    kinds = {v["kind"] for v in re["per_frame"].values()}
    assert kinds == {"turntable"} and set(r["vectors"]) == set(re["per_frame"])
    for fid, v in r["vectors"].items():
        d = np.array(v["points"])[:, 2:]
        assert np.sqrt(np.mean(d ** 2)) == pytest.approx(re["per_frame"][fid]["rms_px"], abs=1e-4)
    # cached: a second call gives the same document
    assert run_residuals(folder) == r


def test_camchain_says_what_it_drops_and_the_loss_is_measured(solved_run):
    folder, result = solved_run
    sizes = {cid: (1280, 1024) for cid in result.cameras}
    losses = kalibr_losses(result, sizes)
    k3s = {cid: c.intrinsics.dist[4] for cid, c in result.cameras.items()}
    assert len(losses) == sum(1 for v in k3s.values() if v != 0) == 3
    text = kalibr_camchain(result, sizes)
    assert text.splitlines()[1].startswith("# WARNING") and all(m in text for m in losses)
    for cid, k3 in k3s.items():
        intr = result.cameras[cid].intrinsics
        shift = k3_corner_shift_px(intr.fx, intr.fy, intr.cx, intr.cy, k3, 1280, 1024)
        assert f"camera {cid}: k3 = {k3:.6g}" in " ".join(losses) and f"{shift:.2f} px" in " ".join(losses)
    # the shift is what projecting the farthest corner's ray with and without k3 gives
    import cv2
    intr = result.cameras["x"].intrinsics
    K = intr.camera_matrix()
    shifts = []
    for u, v in [(0, 0), (1279, 0), (0, 1023), (1279, 1023)]:
        ray = np.array([[[(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0]]])
        with_k3 = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.array([0, 0, 0, 0, intr.dist[4]], float))[0]
        without = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.zeros(5))[0]
        shifts.append(np.linalg.norm(with_k3 - without))
    assert max(shifts) == pytest.approx(
        k3_corner_shift_px(intr.fx, intr.fy, intr.cx, intr.cy, intr.dist[4], 1280, 1024), rel=1e-6)
