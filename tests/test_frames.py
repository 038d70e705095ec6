"""Frames, rotations and Euler angles (solver/frames.py) and the camera model (solver/camera.py).

The authority is ../shared/design/CONVENTIONS.md; the paper (Sensors 2017, 17, 655) is
checked where it is unambiguous. Degrees and millimetres at the interface.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from solver import frames as F
from solver.camera import PinholeCamera
from solver.dataset import Intrinsics

# --- reference values (paper, Tables 2 and 3) ---------------------------------------------

TABLE3_EULER = {
    "x": (-0.5788, -90.3523, 0.0395),
    "y": (90.1636, -0.5501, 0.1925),
    "z": (-0.1076, -0.7211, 1.1690),
}
TABLE3_R_BK_B = {
    "x": (76.1319, -36.8373, 78.8949),
    "y": (-32.5004, 75.7149, 76.9967),
    "z": (34.1604, 30.8251, 119.7096),
}
TABLE2_X = Intrinsics(fx=1599.26136, fy=1599.93302, cx=632.61591, cy=522.17870,
                      dist=(-0.13013, 0.28701, -0.00040, -0.00004, 0.0))


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _random_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-180.0, 180.0, size=(n, 3))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# The elementary rotations written out from CONVENTIONS.md, independent of the module.
def _conv_R1(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])


def _conv_R2(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def _conv_R3(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def _conv_Rx(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _conv_Rz(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _paper_eq9(phi: float, theta: float, psi: float) -> dict[str, float]:
    """Paper eq. (9) with all increments zero, entry by entry as printed.

    The paper prints r31 twice (and with a stray cos(phi) instead of cos(phi + dphi)); r12, r22,
    r31, r32, r33 are unambiguous. The other four are the printed ones, which agree with
    CONVENTIONS.md's C = R3(psi) R1(phi) R2(theta) as well.
    """
    sf, cf = np.sin(np.radians(phi)), np.cos(np.radians(phi))
    st, ct = np.sin(np.radians(theta)), np.cos(np.radians(theta))
    sp, cp = np.sin(np.radians(psi)), np.cos(np.radians(psi))
    return {
        "r11": cp * ct + sp * st * sf,
        "r12": sp * cf,
        "r13": -cp * st + sp * ct * sf,
        "r21": -sp * ct + cp * st * sf,
        "r22": cp * cf,
        "r23": sp * st + cp * ct * sf,
        "r31": cf * st,
        "r32": -sf,
        "r33": ct * cf,
    }


def _entry(C: np.ndarray, name: str) -> float:
    return C[int(name[1]) - 1, int(name[2]) - 1]


# --- elementary rotations -----------------------------------------------------------

@pytest.mark.parametrize("angle", [-170.0, -90.0, -12.5, 0.0, 0.3, 45.0, 90.0, 133.0])
def test_elementary_rotations_match_conventions(angle):
    np.testing.assert_allclose(F.R1(angle), _conv_R1(angle), atol=1e-15)
    np.testing.assert_allclose(F.R2(angle), _conv_R2(angle), atol=1e-15)
    np.testing.assert_allclose(F.R3(angle), _conv_R3(angle), atol=1e-15)
    np.testing.assert_allclose(F.Rx(angle), _conv_Rx(angle), atol=1e-15)
    np.testing.assert_allclose(F.Rz(angle), _conv_Rz(angle), atol=1e-15)
    # Frame rotations R1, R3 are the transposes of the active Rx, Rz.
    np.testing.assert_allclose(F.R1(angle), F.Rx(angle).T, atol=1e-15)
    np.testing.assert_allclose(F.R3(angle), F.Rz(angle).T, atol=1e-15)


def test_active_rotations_turn_axes_counterclockwise():
    np.testing.assert_allclose(F.Rz(90.0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(F.Rx(90.0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


# --- Euler 2-1-3: paper eq. (9) -------------------------------------------------------

def test_euler213_is_R3_R1_R2_of_conventions():
    for phi, theta, psi in _random_angles(_rng(1), 100):
        expected = _conv_R3(psi) @ _conv_R1(phi) @ _conv_R2(theta)
        np.testing.assert_allclose(F.euler213_to_matrix((phi, theta, psi)), expected, atol=1e-14)


@pytest.mark.parametrize("name", ["r12", "r22", "r31", "r32", "r33"])
def test_eq9_unambiguous_entries(name):
    for phi, theta, psi in _random_angles(_rng(2), 200):
        C = F.euler213_to_matrix((phi, theta, psi))
        assert _entry(C, name) == pytest.approx(_paper_eq9(phi, theta, psi)[name], abs=1e-14)


@pytest.mark.parametrize("name", ["r11", "r13", "r21", "r23"])
def test_eq9_remaining_entries_as_printed(name):
    for phi, theta, psi in _random_angles(_rng(3), 200):
        C = F.euler213_to_matrix((phi, theta, psi))
        assert _entry(C, name) == pytest.approx(_paper_eq9(phi, theta, psi)[name], abs=1e-14)


def test_euler213_gives_proper_rotations():
    for angles in _random_angles(_rng(4), 50):
        C = F.euler213_to_matrix(angles)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(C) == pytest.approx(1.0, abs=1e-14)


# --- small angles: eqs. (A2)/(A3) -------------------------------------------------------

def test_small_angle_matrix_is_eq_A2_A3():
    phi, theta, psi = 0.3, -0.2, 0.1
    p, t, s = np.radians([phi, theta, psi])
    expected = np.array([[1, s, -t], [-s, 1, p], [t, -p, 1]])
    np.testing.assert_allclose(F.small_angle_matrix((phi, theta, psi)), expected, atol=1e-16)


def test_small_angle_matrix_is_second_order_accurate():
    rng = _rng(5)
    for _ in range(20):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        errors = {}
        for size_deg in (0.1, 0.01):
            angles = direction * size_deg
            errors[size_deg] = np.abs(F.small_angle_matrix(angles) - F.euler213_to_matrix(angles)).max()
            # The neglected terms are products of two angles (and 1 - cos): below angle^2.
            assert errors[size_deg] <= np.radians(size_deg) ** 2
        ratio = errors[0.1] / errors[0.01]
        assert 90.0 < ratio < 110.0, ratio


# --- Euler 2-1-3: matrix to angles ----------------------------------------------------

def test_round_trip_both_branches():
    for angles in _random_angles(_rng(6), 300):
        C = F.euler213_to_matrix(angles)
        first, second = F.matrix_to_euler213_branches(C)
        assert abs(first[0]) <= 90.0 + 1e-9
        assert abs(second[0]) >= 90.0 - 1e-9
        for branch in (first, second):
            assert np.all(branch > -180.0 - 1e-9) and np.all(branch <= 180.0 + 1e-9)
            np.testing.assert_allclose(F.euler213_to_matrix(branch), C, atol=1e-12)
        # The input angles are one of the two branches (up to wrapping).
        wrapped = F._wrap180(np.asarray(angles))
        nearest = min((first, second), key=lambda b: np.abs(F._wrap180(b - wrapped)).max())
        np.testing.assert_allclose(F._wrap180(nearest - wrapped), 0.0, atol=1e-9)


def test_matrix_to_euler_without_nominal_is_the_small_phi_branch():
    for angles in _random_angles(_rng(7), 50):
        C = F.euler213_to_matrix(angles)
        np.testing.assert_array_equal(F.matrix_to_euler213(C), F.matrix_to_euler213_branches(C)[0])


@pytest.mark.parametrize("cam", ["x", "y", "z"])
def test_table3_angles_come_back_given_their_nominal(cam):
    nominal = TABLE3_EULER[cam]
    C = F.euler213_to_matrix(nominal)
    np.testing.assert_allclose(F.matrix_to_euler213(C, nominal), nominal, atol=1e-9)
    # Also for an estimate a little off the truth, as a solver would report it: same branch,
    # angles that give the estimate back.
    C_est = F.rotvec_to_matrix(np.radians([0.02, -0.03, 0.01])) @ C
    back = F.matrix_to_euler213(C_est, nominal)
    np.testing.assert_allclose(F.euler213_to_matrix(back), C_est, atol=1e-12)
    diff = F._wrap180(back - np.asarray(nominal))
    assert abs(diff[0]) < 0.05
    if cam == "y":
        # Gimbal lock (phi ~ 90°): theta and psi are ill-conditioned one by one (here they move by
        # about 12° for a 0.04° rotation), only theta - psi is well determined.
        assert abs(diff[1]) > 1.0
        assert abs(diff[1] - diff[2]) < 0.05
    else:
        assert np.abs(diff).max() < 0.05


def test_camera_y_is_on_the_large_phi_branch():
    nominal = TABLE3_EULER["y"]
    C = F.euler213_to_matrix(nominal)
    back = F.matrix_to_euler213(C, nominal)
    assert abs(back[0]) > 90.0
    np.testing.assert_allclose(back, nominal, atol=1e-9)
    # Without the nominal the other branch comes back: same rotation, |phi| < 90.
    other = F.matrix_to_euler213(C)
    assert abs(other[0]) < 90.0
    np.testing.assert_allclose(other, [180.0 - nominal[0], nominal[1] + 180.0, nominal[2] - 180.0], atol=1e-9)
    np.testing.assert_allclose(F.euler213_to_matrix(other), C, atol=1e-12)


def test_camera_x_comes_back_on_its_branch():
    nominal = TABLE3_EULER["x"]
    C = F.euler213_to_matrix(nominal)
    np.testing.assert_allclose(F.matrix_to_euler213(C, nominal), nominal, atol=1e-9)
    np.testing.assert_allclose(F.matrix_to_euler213(C), nominal, atol=1e-9)


def test_branch_choice_follows_the_nominal():
    C = F.euler213_to_matrix((30.0, 20.0, 10.0))
    np.testing.assert_allclose(F.matrix_to_euler213(C, (25.0, 25.0, 5.0)), (30.0, 20.0, 10.0), atol=1e-9)
    np.testing.assert_allclose(F.matrix_to_euler213(C, (150.0, -160.0, -170.0)), (150.0, -160.0, -170.0), atol=1e-9)


@pytest.mark.parametrize("phi", [90.0, -90.0])
def test_round_trip_at_exact_gimbal_lock(phi):
    # At phi = ±90° r31, r33, r12 and r22 are all cos(phi) times something: for a matrix whose
    # entries are exactly 0 there (written by hand, or from exact arithmetic) theta and psi
    # cannot come from them; only theta - psi (phi = +90) or theta + psi (phi = -90) is defined.
    # (Failed before commit 63db02b: it returned theta = psi = 0, 30° off.)
    s, c = np.sin(np.radians(30.0)), np.cos(np.radians(30.0))
    sf = np.sign(phi)
    C = np.array([[c, 0.0, sf * s], [-s, 0.0, sf * c], [0.0, -sf, 0.0]])  # R3(30) R1(phi), exactly
    np.testing.assert_allclose(C, F.euler213_to_matrix((phi, 0.0, 30.0)), atol=1e-15)
    for branch in F.matrix_to_euler213_branches(C):
        assert F.rotation_angle_deg(F.euler213_to_matrix(branch), C) < 1e-9, branch
    # The same rotation written with theta instead of psi.
    C2 = F.euler213_to_matrix((phi, 30.0 * -sf, 0.0))
    np.testing.assert_allclose(C2, C, atol=1e-15)


def test_round_trip_near_gimbal_lock():
    rng = _rng(18)
    for d in (1e-2, 1e-4, 1e-6):
        for _ in range(50):
            theta, psi = rng.uniform(-180.0, 180.0, 2)
            C = F.nearest_rotation(F.euler213_to_matrix((90.0 - d, theta, psi)))  # with rounding noise
            for branch in F.matrix_to_euler213_branches(C):
                assert F.rotation_angle_deg(F.euler213_to_matrix(branch), C) < 1e-5


# --- Table 3 sanity check (CONVENTIONS.md) -------------------------------------------

@pytest.mark.parametrize("cam, axis", [("x", 0), ("y", 1), ("z", 2)])
def test_table3_cameras_look_outward(cam, axis):
    C_k_b = F.euler213_to_matrix(TABLE3_EULER[cam])
    optic_axis_b = C_k_b[:, 2]  # the camera's z axis in body coordinates
    unit = np.eye(3)[axis]
    assert optic_axis_b @ unit > 0.999, optic_axis_b
    r_bk_b = np.asarray(TABLE3_R_BK_B[cam])
    assert r_bk_b[axis] > 70.0  # a large positive component along the optic axis
    assert optic_axis_b @ r_bk_b > 70.0


def test_table3_camera_x_position_is_as_conventions_say():
    np.testing.assert_allclose(TABLE3_R_BK_B["x"], (76, -37, 79), atol=1.0)


# --- turntable kinematics -----------------------------------------------------------

def test_C_b_t_default_is_Rx_aux_Rz_main():
    rng = _rng(8)
    for main, aux in rng.uniform(-180, 180, size=(30, 2)):
        np.testing.assert_allclose(F.C_b_t(main, aux), _conv_Rx(aux) @ _conv_Rz(main), atol=1e-14)
        np.testing.assert_allclose(F.C_b_t(main, aux, F.Kinematics.OUTER_AUX_X), _conv_Rx(aux) @ _conv_Rz(main),
                                   atol=1e-14)
        np.testing.assert_allclose(F.C_b_t(main, aux, "outer-main-z/inner-aux-x"), _conv_Rz(main) @ _conv_Rx(aux),
                                   atol=1e-14)
        np.testing.assert_allclose(F.C_b_t(main, aux, F.Kinematics.OUTER_MAIN_Z), _conv_Rz(main) @ _conv_Rx(aux),
                                   atol=1e-14)


def test_C_b_t_at_zero_is_identity():
    for k in F.Kinematics:
        np.testing.assert_array_equal(F.C_b_t(0.0, 0.0, k), np.eye(3))


def test_main_90_maps_X_b_to_Y_t():
    for k in F.Kinematics:
        np.testing.assert_allclose(F.C_b_t(90.0, 0.0, k) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # The two kinematics differ when both axes move: aux outer lifts Y_t to Z_t.
    np.testing.assert_allclose(F.C_b_t(90.0, 90.0) @ [1, 0, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(F.C_b_t(90.0, 90.0, F.Kinematics.OUTER_MAIN_Z) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_kinematics_names_are_the_manifest_keys():
    assert F.Kinematics("outer-aux-x/inner-main-z") is F.Kinematics.OUTER_AUX_X
    assert F.Kinematics("outer-main-z/inner-aux-x") is F.Kinematics.OUTER_MAIN_Z
    with pytest.raises(ValueError):
        F.C_b_t(0.0, 0.0, "inner-everything")


# --- camera pose in the world ------------------------------------------------------

def test_camera_pose_in_world_by_hand():
    # Turntable aligned with the board, body turned 90° about Z_t, camera aligned with the body.
    C_k_w, r_wk_w = F.camera_pose_in_world(
        C_t_w=np.eye(3), r_wt_w=np.array([10.0, 20.0, -500.0]), C_b_t_now=F.C_b_t(90.0, 0.0),
        mount_height_mm=100.0, C_k_b=np.eye(3), r_bk_b=np.array([30.0, 0.0, 50.0]),
    )
    # r_tb^b + r_bk^b = (30, 0, 150); turned by 90° about Z: (0, 30, 150).
    np.testing.assert_allclose(r_wk_w, [10.0, 50.0, -350.0], atol=1e-12)
    np.testing.assert_allclose(C_k_w, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_camera_pose_in_world_matches_homogeneous_chain():
    rng = _rng(9)
    for _ in range(20):
        C_t_w, C_k_b = _random_rotation(rng), _random_rotation(rng)
        r_wt_w, r_bk_b = rng.uniform(-500, 500, 3), rng.uniform(-100, 100, 3)
        h = rng.uniform(50, 150)
        main, aux = rng.uniform(-180, 180, 2)

        def T(R, t):
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R, t
            return M

        # T_k^w = T_t^w T_b^t T_k^b: the body frame sits at (0, 0, h) in a frame that turns with
        # the platform about O_t.
        T_kw = T(C_t_w, r_wt_w) @ T(F.C_b_t(main, aux), np.zeros(3)) @ T(np.eye(3), [0, 0, h]) @ T(C_k_b, r_bk_b)
        C_k_w, r_wk_w = F.camera_pose_in_world(C_t_w, r_wt_w, F.C_b_t(main, aux), h, C_k_b, r_bk_b)
        np.testing.assert_allclose(C_k_w, T_kw[:3, :3], atol=1e-12)
        np.testing.assert_allclose(r_wk_w, T_kw[:3, 3], atol=1e-9)


def test_body_origin_in_world():
    C_t_w = F.euler213_to_matrix((-0.0110, 0.1263, 0.0861))
    r_wt_w = np.array([34.0949, -128.9281, -684.7134])
    r_wb_w = F.body_origin_in_world(C_t_w, r_wt_w, 107.80)
    np.testing.assert_allclose(r_wb_w, r_wt_w + C_t_w[:, 2] * 107.80, atol=1e-12)
    # Table 3's r_wb^w (the caliper z, with the paper's own sign for Z_w).
    np.testing.assert_allclose(r_wb_w, (33.8407, -128.9401, -576.9100), atol=0.05)
    turned = F.body_origin_in_world(C_t_w, r_wt_w, 107.80, F.C_b_t(0.0, 90.0))
    np.testing.assert_allclose(turned, r_wt_w + C_t_w @ [0, -107.80, 0], atol=1e-12)


# --- OpenCV poses ---------------------------------------------------------------------

def test_rvec_tvec_round_trip():
    rng = _rng(10)
    for _ in range(30):
        C_k_w, r_wk_w = _random_rotation(rng), rng.uniform(-800, 800, 3)
        rvec, tvec = F.pose_to_rvec_tvec(C_k_w, r_wk_w)
        assert rvec.shape == (3,) and tvec.shape == (3,)
        C_back, r_back = F.rvec_tvec_to_pose(rvec, tvec)
        np.testing.assert_allclose(C_back, C_k_w, atol=1e-12)
        np.testing.assert_allclose(r_back, r_wk_w, atol=1e-9)
        # OpenCV meaning: X_cam = R X_world + t; the camera centre maps to the origin.
        R = F.rotvec_to_matrix(rvec)
        np.testing.assert_allclose(R @ r_wk_w + tvec, 0.0, atol=1e-9)


def test_rvec_tvec_accepts_opencv_shapes():
    rng = _rng(11)
    C_k_w, r_wk_w = _random_rotation(rng), rng.uniform(-800, 800, 3)
    rvec, tvec = F.pose_to_rvec_tvec(C_k_w, r_wk_w)
    C_back, r_back = F.rvec_tvec_to_pose(rvec.reshape(3, 1), tvec.reshape(3, 1))
    np.testing.assert_allclose(C_back, C_k_w, atol=1e-12)
    np.testing.assert_allclose(r_back, r_wk_w, atol=1e-9)


def test_rvec_tvec_projection_agrees_with_opencv():
    cam = PinholeCamera.from_intrinsics(TABLE2_X, 1280, 1024)
    rng = _rng(12)
    # Camera 500 mm in front of the board (on the -Z_w side), looking at it, slightly tilted.
    C_k_w = F.rotvec_to_matrix(np.radians([5.0, -8.0, 30.0]))
    r_wk_w = np.array([80.0, 60.0, -500.0])
    points_w = np.c_[rng.uniform(-50, 200, (40, 2)), np.zeros(40)]
    rvec, tvec = F.pose_to_rvec_tvec(C_k_w, r_wk_w)
    uv_cv, _ = cv2.projectPoints(points_w, rvec, tvec, cam.K, cam.dist)
    uv_cv = uv_cv.reshape(-1, 2)
    # Projection of C_w^k (p - r_wk^w), through the module and by hand (distortion included).
    pts_cam = (C_k_w.T @ (points_w - r_wk_w).T).T
    np.testing.assert_allclose(cam.project(pts_cam), uv_cv, atol=1e-9)
    uv_world, in_front = cam.project_world(points_w, C_k_w, r_wk_w)
    np.testing.assert_allclose(uv_world, uv_cv, atol=1e-9)
    assert in_front.all()
    x, y = pts_cam[:, 0] / pts_cam[:, 2], pts_cam[:, 1] / pts_cam[:, 2]
    k1, k2, p1, p2, k3 = TABLE2_X.dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    np.testing.assert_allclose(np.c_[TABLE2_X.fx * xd + TABLE2_X.cx, TABLE2_X.fy * yd + TABLE2_X.cy], uv_cv,
                               atol=1e-9)


def test_project_world_flags_points_behind():
    cam = PinholeCamera.from_intrinsics(TABLE2_X, 1280, 1024)
    _, in_front = cam.project_world(np.array([[0.0, 0.0, 100.0], [0.0, 0.0, -100.0]]), np.eye(3), np.zeros(3))
    assert in_front.tolist() == [True, False]


def test_normalized_rays_invert_projection_and_inside():
    cam = PinholeCamera.from_intrinsics(TABLE2_X, 1280, 1024)
    rng = _rng(13)
    xy = rng.uniform(-0.3, 0.3, (50, 2))
    uv = cam.project(np.c_[xy, np.ones(50)] * 400.0)
    np.testing.assert_allclose(cam.normalized_rays(uv), xy, atol=1e-7)
    edges = np.array([[-0.5, -0.5], [1279.5, 1023.5], [-0.6, 10.0], [10.0, 1023.6], [640.0, 512.0]])
    assert cam.inside(edges).tolist() == [True, True, False, False, True]
    assert cam.inside(edges, margin_px=40.0).tolist() == [False, False, False, False, True]


# --- rotation vectors and errors ------------------------------------------------------

def test_skew_is_cross_product():
    rng = _rng(14)
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(F.skew(a) @ b, np.cross(a, b), atol=1e-14)


def test_rotvec_round_trip():
    rng = _rng(15)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0.0, 3.0) / np.linalg.norm(v)
        R = F.rotvec_to_matrix(v)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(F.matrix_to_rotvec(R), v, atol=1e-10)
    # exp([v]x) for a small v is I + [v]x to first order.
    v = np.array([1e-6, -2e-6, 3e-6])
    np.testing.assert_allclose(F.rotvec_to_matrix(v), np.eye(3) + F.skew(v), atol=1e-11)


def test_tiny_rotations_are_not_rounded_away():
    # cv2.Rodrigues returns an exact zero below about 5.7e-4°; the errors measured here are smaller.
    for size in (1e-9, 1e-7, 1e-5):
        v = np.array([size, -2 * size, 3 * size])
        np.testing.assert_allclose(F.matrix_to_rotvec(F.rotvec_to_matrix(v)), v, rtol=1e-6, atol=0.0)
    C_true = F.euler213_to_matrix(TABLE3_EULER["x"])
    delta_deg = np.array([1e-5, 0.0, -2e-5])  # about 0.04 and 0.07 arcsec
    C_est = F.rotvec_to_matrix(np.radians(delta_deg)) @ C_true
    np.testing.assert_allclose(F.rotation_error_body_deg(C_est, C_true), delta_deg, rtol=1e-4, atol=1e-12)


def test_rotation_error_body_deg_returns_delta():
    rng = _rng(16)
    for _ in range(30):
        C_true = _random_rotation(rng)
        delta_deg = rng.uniform(-1.0, 1.0, 3)
        C_est = F.rotvec_to_matrix(np.radians(delta_deg)) @ C_true
        np.testing.assert_allclose(F.rotation_error_body_deg(C_est, C_true), delta_deg, atol=1e-9)
        assert F.rotation_angle_deg(C_est, C_true) == pytest.approx(np.linalg.norm(delta_deg), abs=1e-9)
        # The total angle is the angle of C_est^T C_true (CONVENTIONS.md), either way round.
        M = C_est.T @ C_true
        angle = np.degrees(np.arccos(np.clip((np.trace(M) - 1) / 2, -1, 1)))
        assert F.rotation_angle_deg(C_est, C_true) == pytest.approx(angle, abs=1e-6)
        assert F.rotation_angle_deg(C_true, C_est) == pytest.approx(angle, abs=1e-6)


def test_rotation_error_about_body_axes_on_camera_y():
    # Near gimbal lock the Euler angles jump around, the body-axis error stays exact.
    C_true = F.euler213_to_matrix(TABLE3_EULER["y"])
    delta = np.array([0.05, 0.0, -0.02])
    C_est = F.rotvec_to_matrix(np.radians(delta)) @ C_true
    np.testing.assert_allclose(F.rotation_error_body_deg(C_est, C_true), delta, atol=1e-10)
    np.testing.assert_array_equal(F.rotation_error_body_deg(C_true, C_true), 0.0)


def test_nearest_rotation():
    rng = _rng(17)
    R = _random_rotation(rng)
    noisy = R + rng.normal(scale=1e-3, size=(3, 3))
    P = F.nearest_rotation(noisy)
    np.testing.assert_allclose(P @ P.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(P) == pytest.approx(1.0)
    assert F.rotation_angle_deg(P, R) < 0.2
    np.testing.assert_allclose(F.nearest_rotation(R), R, atol=1e-12)
    # A reflection is projected onto a proper rotation, never onto det -1.
    assert np.linalg.det(F.nearest_rotation(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)
