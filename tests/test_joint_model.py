"""The joint estimator on simulated corners (no images): options, kinematics and the model itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from simulators.capture import simulated_corners
from simulators.scene import load_scenario
from solver.calibrate import calibrate_joint
from solver.dataset import Dataset, Gauge
from solver.frames import C_b_t, Kinematics, rotation_error_body_deg
from solver.joint import SparseJacobian, column_groups, corner_row_scale, finite_difference_steps, levenberg_marquardt
from solver.model import ModelOptions, ParameterLayout, distort_project, rodrigues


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
    only from 0.099 to 0.100 px) but biases the installation by tens of formal σ: why the option
    exists. The frame-level check sees the frames disagree and inflates σ, but a bias the
    frames share stays far beyond it."""
    sc = load_scenario("paper")
    tilted = sc.model_copy(update={"turntable": sc.turntable.model_copy(update={"axis_nonorthogonality_deg": 0.3})})
    truth, result, _ = _solve(tilted)

    def worst(sigma: str) -> float:
        return max(
            np.max(np.abs(rotation_error_body_deg(np.array(result.cameras[c].rotation_cam_to_body),
                                                  np.array(truth.cameras[c].rotation_cam_to_body))
                          / np.array(getattr(result.cameras[c], sigma).rotation_body_deg)))
            for c in truth.cameras)
    assert worst("sigma_formal") > 20
    assert worst("sigma") > 10 and result.systematic_check["inflated"]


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


# --- the exact Jacobian --------------------------------------------------------------------

def _layout_variant(solution, *, caliper: bool, nonorthogonality: bool):
    """The solution's layout with the other gauge and/or ε as a parameter, and a point off the optimum
    where every rotation parameter is far from zero (so SO(3)'s left Jacobian is not the identity)."""
    lay = solution.layout
    x = solution.x.copy()
    gauge = lay.gauge
    if caliper:
        # the caliper value that gives the same h: b_z = r_wt_z + C_t^w[2, 2] h
        gauge = Gauge(body_origin_world_z_mm=float(lay.r_wt_w(x)[2] + lay.C_t_w(x)[2, 2] * lay.mount_height(x)))
    options = ModelOptions(kinematics=lay.options.kinematics, reading_sigma_arcsec=lay.options.reading_sigma_arcsec,
                           estimate_nonorthogonality=nonorthogonality)
    variant = ParameterLayout(camera_ids=lay.camera_ids, frames=lay.frames, gauge=gauge, options=options,
                              C_k_b0=lay.C_k_b0, C_t_w0=lay.C_t_w0)
    if nonorthogonality:
        x = np.insert(x, lay.o_nonorth, 0.3)   # deg
    rng = np.random.default_rng(5)
    for k in range(len(lay.camera_ids)):
        o = variant.camera_offset(k) + 9
        x[o:o + 3] += rng.normal(0.0, 0.05, 3)
    x[variant.o_turntable:variant.o_turntable + 3] += rng.normal(0.0, 0.05, 3)
    x[variant.o_readings:variant.o_free] += rng.normal(0.0, 20.0, variant.o_free - variant.o_readings)
    return variant, x


def _finite_difference_jacobian(layout, x, sigma_px):
    fun = lambda p: layout.residuals(p, sigma_px)  # noqa: E731
    return SparseJacobian(fun, layout.sparsity(), column_groups(layout),
                          lambda p: finite_difference_steps(layout, p))(x).toarray()


@pytest.mark.parametrize("kinematics", ["paper", "outer-main-z"])
def test_exact_jacobian_matches_central_differences(kinematics):
    """Every column of the chain-rule Jacobian agrees with central differences on the paper station to
    1e-6 of the column's largest entry (measured: at most 2e-7, the differences' own O(h²) error),
    with either gauge, with ε estimated or not, and for both kinematic chains; and it has no entry
    outside the declared sparsity."""
    sc = load_scenario("paper")
    if kinematics == "outer-main-z":
        sc = sc.model_copy(update={"cameras": [c for c in sc.cameras if c.id != "x"],
                                   "turntable": sc.turntable.model_copy(update={"kinematics": Kinematics.OUTER_MAIN_Z})})
    _, _, solution = _solve(sc)
    for caliper, nonorth in [(False, False), (True, False), (False, True), (True, True)]:
        layout, x = _layout_variant(solution, caliper=caliper, nonorthogonality=nonorth)
        exact = layout.jacobian(x, 0.1).toarray()
        numeric = _finite_difference_jacobian(layout, x, 0.1)
        scale = np.maximum(np.abs(numeric).max(axis=0), 1e-12)
        worst = np.max(np.abs(exact - numeric) / scale)
        assert worst < 1e-6, (caliper, nonorth, worst)
        assert not np.any(exact[layout.sparsity().toarray() == 0])
        A, g = layout.normal_equations(x, 0.1, r=layout.residuals(x, 0.1))
        np.testing.assert_allclose(A, exact.T @ exact, rtol=1e-9, atol=1e-9 * np.abs(A).max())
        np.testing.assert_allclose(g, exact.T @ layout.residuals(x, 0.1), rtol=1e-9, atol=1e-9 * np.abs(g).max())


def test_solution_is_the_one_finite_differences_give():
    """Levenberg-Marquardt with the exact Jacobian lands where the same solver with finite-difference
    Jacobians lands (the estimator before the exact Jacobian), to 1e-4 σ of every parameter."""
    _, _, solution = _solve(load_scenario("paper"))
    layout = solution.layout
    # corners weighed by their camera's σ, as the solve does
    scale = corner_row_scale(layout, [solution.sigma_px_per_camera[c] for c in layout.camera_ids])
    fun = lambda p: layout.residuals(p, 1.0) * scale  # noqa: E731
    fd = SparseJacobian(fun, layout.sparsity(), column_groups(layout), lambda p: finite_difference_steps(layout, p))

    def fd_normal(p, w, r):
        Jw = fd(p).multiply(w[:, None]).tocsr()
        return (Jw.T @ Jw).toarray(), Jw.T @ (w * r)

    start = solution.x + 1e-3 * solution.sigma() * np.random.default_rng(1).standard_normal(layout.size) * 100
    exact = levenberg_marquardt(fun, lambda p, w, r: layout.normal_equations(p, 1.0, w * scale, r / scale), start)
    numeric = levenberg_marquardt(fun, fd_normal, start)
    assert exact.converged and numeric.converged
    assert np.max(np.abs(exact.x - numeric.x) / solution.sigma()) < 1e-4
    # the solve's second pass weighed each camera at the σ of its first pass; the reported σ is the
    # second pass's (1-2 % apart), which moves the optimum by about 1e-4 σ
    assert np.max(np.abs(exact.x - solution.x) / solution.sigma()) < 1e-3


def test_batched_log_map_matches_scipy_from_zero_to_pi():
    """The batched rotation vectors (solver/frames.py, used by the closed-form start) equal SciPy's to 1e-15
    relative, for tiny angles (1e-9 rad), ordinary ones and angles within 1e-7 of π."""
    from scipy.spatial.transform import Rotation

    from solver.frames import rotation_vectors
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(300, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    angles = np.r_[np.full(50, 1e-9), np.full(50, 1e-4), rng.uniform(0.0, np.pi, 150), np.full(50, np.pi - 1e-7)]
    v = np.r_[unit * angles[:, None], np.zeros((1, 3))]
    R = Rotation.from_rotvec(v).as_matrix()
    got = rotation_vectors(R.reshape(-1, 3, 3, 1).transpose(3, 0, 1, 2))[0]
    want = Rotation.from_matrix(R).as_rotvec()
    assert got.shape == want.shape
    assert np.all(np.abs(got - want) <= 1e-15 + 1e-14 * np.linalg.norm(want, axis=1, keepdims=True))


def test_structured_solver_equals_the_dense_one():
    """The Schur-complement solve and inverse of the normal matrix (per-frame blocks eliminated)
    equal NumPy's dense solve and inverse to 1e-9 relative on the paper station."""
    from solver.joint import StructuredSolver

    _, _, solution = _solve(load_scenario("paper"))
    lay = solution.layout
    A, g = lay.normal_equations(solution.x, solution.sigma_px, r=lay.residuals(solution.x, solution.sigma_px))
    damped = A + 1e-3 * np.diag(np.diag(A))
    structured = StructuredSolver(damped, lay.o_readings, lay.nuisance_blocks())
    dense = np.linalg.solve(damped, g)
    assert np.abs(structured.solve(g) - dense).max() < 1e-9 * np.abs(dense).max()
    norms = np.sqrt(np.diag(A))
    scaled = A / np.outer(norms, norms)
    inverse = np.linalg.inv(scaled)
    got = StructuredSolver(scaled, lay.o_readings, lay.nuisance_blocks()).inverse()
    assert np.abs(got - inverse).max() < 1e-9 * np.abs(inverse).max()
    np.testing.assert_allclose(got, got.T, rtol=0, atol=1e-9 * np.abs(inverse).max())
