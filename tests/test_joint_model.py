"""The joint estimator on simulated corners (no images): options, kinematics and the model itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from simulators.capture import simulated_corners
from simulators.scene import load_scenario
from solver.calibrate import calibrate_joint
from solver.dataset import Dataset
from solver.frames import C_b_t, Kinematics, rotation_error_body_deg
from solver.model import distort_project, rodrigues


def _solve(scenario, seed=3, **kw):
    manifest, obs = simulated_corners(scenario, seed)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    result, solution = calibrate_joint(obs, sizes, manifest.gauge, kinematics=manifest.turntable.kinematics, **kw)
    return Dataset(root=None, manifest=manifest).truth_result(), result, solution


def test_distortion_model_matches_opencv():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-300, 300, (50, 2)), rng.uniform(400, 900, 50)]
    intr = np.array([1600.0, 1590.0, 640.0, 512.0, -0.13, 0.28, -4e-4, 3e-4, 0.05])
    K = np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, intr[4:])
    assert np.abs(distort_project(pts, np.tile(intr, (50, 1))) - ref.reshape(-1, 2)).max() < 1e-9


def test_batched_rodrigues_matches_opencv():
    v = np.array([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], [0.3, -0.2, 0.1], [2.0, 1.0, -0.5]])
    for vi, R in zip(v, rodrigues(v)):
        assert np.allclose(R, cv2.Rodrigues(vi)[0], atol=1e-12)


def test_axis_nonorthogonality_is_recovered_when_asked():
    sc = load_scenario("paper")
    tilted = sc.model_copy(update={"turntable": sc.turntable.model_copy(update={"axis_nonorthogonality_deg": 0.05})})
    truth, result, _ = _solve(tilted, estimate_nonorthogonality=True)
    eps = result.turntable.model_extra["axis_nonorthogonality_deg"]
    sigma = result.turntable.model_extra["axis_nonorthogonality_sigma_deg"]
    assert abs(eps - 0.05) < 4 * sigma and sigma < 0.02
    for cid in truth.cameras:
        err = rotation_error_body_deg(np.array(result.cameras[cid].rotation_cam_to_body),
                                      np.array(truth.cameras[cid].rotation_cam_to_body))
        assert np.all(np.abs(err) < 4 * np.array(result.cameras[cid].sigma.rotation_body_deg))


def test_an_ignored_nonorthogonality_biases_the_rig_far_beyond_its_sigma():
    """0.3° of axis tilt left out of the model is absorbed by C_t^w and C_k^b (the corner σ moves
    only from 0.099 to 0.100 px) but biases the installation by tens of σ: why the option exists."""
    sc = load_scenario("paper")
    tilted = sc.model_copy(update={"turntable": sc.turntable.model_copy(update={"axis_nonorthogonality_deg": 0.3})})
    truth, result, _ = _solve(tilted)
    worst = max(
        np.max(np.abs(rotation_error_body_deg(np.array(result.cameras[c].rotation_cam_to_body),
                                              np.array(truth.cameras[c].rotation_cam_to_body))
                      / np.array(result.cameras[c].sigma.rotation_body_deg)))
        for c in truth.cameras)
    assert worst > 20


def test_other_kinematics_is_solved_with_its_own_chain():
    """Main axis outermost: C_b^t = Rz(main) Rx(aux). Camera X's horizontal optic axis can then never
    be turned up to the board, so this station has cameras Y and Z only."""
    sc = load_scenario("paper")
    other = sc.model_copy(update={"cameras": [c for c in sc.cameras if c.id != "x"],
                                  "turntable": sc.turntable.model_copy(update={"kinematics": Kinematics.OUTER_MAIN_Z})})
    assert not np.allclose(C_b_t(30, 20, Kinematics.OUTER_MAIN_Z), C_b_t(30, 20))
    truth, result, _ = _solve(other)
    for cid in truth.cameras:
        pos = np.array(result.cameras[cid].position_in_body_mm) - np.array(truth.cameras[cid].position_in_body_mm)
        assert np.all(np.abs(pos) < 4 * np.array(result.cameras[cid].sigma.position_in_body_mm))


@pytest.mark.parametrize("name", ["paper-misaligned", "random"])
def test_no_prealignment_needed(name):
    """The closed-form start needs no aligned turntable: a misaligned or random station solves as well."""
    truth, result, solution = _solve(load_scenario(name, 2), seed=2)
    assert solution.sigma_px == pytest.approx(0.1, rel=0.1)
    err = rotation_error_body_deg(np.array(result.turntable.rotation_tt_to_world),
                                  np.array(truth.turntable.rotation_tt_to_world))
    assert np.linalg.norm(err) < 0.1
