"""method=paper (solver/paper_method.py): the chain of the paper's Appendix A on exact and noisy
Zhang poses built from a known station (no images). Angles in degrees, lengths in mm."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solver.dataset import Gauge
from solver.frames import (
    C_b_t,
    Kinematics,
    Rx,
    Rz,
    body_origin_in_world,
    camera_pose_in_world,
    euler213_to_matrix,
    pose_to_rvec_tvec,
    rotvec_to_matrix,
)
from solver.paper_method import (
    PaperMethodError,
    ZhangView,
    a10_rows_aux,
    a10_rows_main,
    solve_paper,
)

# Table 3 of the paper
CAMERAS = {
    "x": ((-0.5788, -90.3523, 0.0395), (76.1319, -36.8373, 78.8949)),
    "y": ((90.1636, -0.5501, 0.1925), (-32.5004, 75.7149, 76.9967)),
    "z": ((-0.1076, -0.7211, 1.1690), (34.1604, 30.8251, 119.7096)),
}
H = 107.8
R_WT_W = np.array([34.0949, -128.9281, -684.7134])
PAPER_T_W = (-0.0110, 0.1263, 0.0861)
PAPER_Z_B = CAMERAS["z"][0]
TINY_T_W = (0.02, -0.03, 0.04)
TINY_Z_B = (0.01, 0.05, -0.03)
MISALIGNED_T_W = (2.0, -3.0, 4.5)          # the paper-misaligned scenario

# Readings (main, aux): camera Z sweeps each axis alone through the zero pose as in the paper
# scenario (main +-45°, aux +-5°); X and Y face the board at (90, 90) and (0, 90).
POSES = {
    "z": [(m, 0.0) for m in (-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)] + [(0.0, a) for a in (-5.0, -2.5, 2.5, 5.0)],
    "x": [(90.0 + d, 90.0) for d in (-10.0, 0.0, 10.0)] + [(90.0, 90.0 + d) for d in (-5.0, 5.0)],
    "y": [(d, 90.0) for d in (-10.0, 0.0, 10.0)] + [(0.0, 90.0 + d) for d in (-5.0, 5.0)],
}


def rot_err_deg(C_est, C_true) -> float:
    """Angle of C_est C_true^T in degrees (scipy: sound down to 1e-12°)."""
    return float(np.degrees(Rotation.from_matrix(np.asarray(C_est) @ np.asarray(C_true).T).magnitude()))


def station(euler_t_w=PAPER_T_W, euler_z_b=PAPER_Z_B):
    C_k_b = {k: euler213_to_matrix(e) for k, (e, _) in CAMERAS.items()}
    C_k_b["z"] = euler213_to_matrix(euler_z_b)
    r_bk_b = {k: np.array(r) for k, (_, r) in CAMERAS.items()}
    return euler213_to_matrix(euler_t_w), C_k_b, r_bk_b


def make_views(euler_t_w=PAPER_T_W, euler_z_b=PAPER_Z_B, poses=POSES, kinematics=Kinematics.OUTER_AUX_X,
               rng=None, sigma_deg=0.0, sigma_mm=0.0):
    """Zhang's poses of every view, exact (or with noise), from the known station."""
    C_t_w, C_k_b, r_bk_b = station(euler_t_w, euler_z_b)
    views = []
    for k, readings in poses.items():
        for n, (main, aux) in enumerate(readings):
            C, r = camera_pose_in_world(C_t_w, R_WT_W, C_b_t(main, aux, kinematics), H, C_k_b[k], r_bk_b[k])
            if rng is not None:
                C = rotvec_to_matrix(np.radians(rng.normal(0.0, sigma_deg, 3))) @ C
                r = r + rng.normal(0.0, sigma_mm, 3)
            views.append(ZhangView(f"{k}-{n:02d}", k, main, aux, C, r))
    return views


def errors(sol, euler_t_w=PAPER_T_W, euler_z_b=PAPER_Z_B):
    """Rotation errors (deg) and largest position component errors (mm) of a solution."""
    C_t_w, C_k_b, r_bk_b = station(euler_t_w, euler_z_b)
    out = {"C_t_w": rot_err_deg(sol.C_t_w, C_t_w),
           "r_wt_w": float(np.abs(sol.r_wt_w - R_WT_W).max()),
           "r_wb_w": float(np.abs(sol.r_wb_w - body_origin_in_world(C_t_w, R_WT_W, H)).max()),
           "h": abs(sol.mount_height_mm - H)}
    for k in C_k_b:
        out[f"C_{k}_b"] = rot_err_deg(sol.C_k_b[k], C_k_b[k])
        out[f"r_b{k}_b"] = float(np.abs(sol.r_bk_b[k] - r_bk_b[k]).max())
    return out


def worst(errs):
    rot = max(v for k, v in errs.items() if k.startswith("C_"))
    pos = max(v for k, v in errs.items() if not k.startswith("C_"))
    return rot, pos


def small_angle_errors(sol, euler_t_w, euler_z_b):
    got = np.array(list(sol.diagnostics["a10_small_angles_deg"].values()))
    return got - np.r_[euler_t_w, euler_z_b]


GAUGE_H = Gauge(mount_height_mm=H)


# --- A10 rows -------------------------------------------------------------------------

def test_a10_row_matches_a8_by_hand_at_30_degrees():
    """A8 at Ω = 30°: C_31 = -α sinΩ + β cosΩ + θ, written out by hand, and the other three rows."""
    s, c = 0.5, np.sqrt(3.0) / 2.0
    rows, rhs, labels = a10_rows_main(30.0, np.arange(9.0).reshape(3, 3))
    assert labels == ["31", "32", "13", "23"]
    np.testing.assert_allclose(rows[0], [-s, c, 0, 0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rows[1], [-c, -s, 0, -1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rows[2], [0, -1, 0, -s, -c, 0], atol=1e-15)
    np.testing.assert_allclose(rows[3], [1, 0, 0, c, -s, 0], atol=1e-15)
    np.testing.assert_array_equal(rhs, [6.0, 7.0, 2.0, 5.0])           # C31, C32, C13, C23

    # A8's C_31 by hand, at the tiny angles, against the exact product A7
    alpha, beta, gamma, phi, theta, psi = np.radians(np.r_[TINY_T_W, TINY_Z_B])
    c31_a8 = -alpha * s + beta * c + theta
    exact = euler213_to_matrix(TINY_T_W) @ Rz(30.0) @ euler213_to_matrix(TINY_Z_B)
    eps = np.radians(0.05)
    assert abs(exact[2, 0] - c31_a8) < eps ** 2                        # A8 drops second order only
    assert rows[0] @ np.array([alpha, beta, gamma, phi, theta, psi]) == pytest.approx(c31_a8, abs=1e-18)


def _first_order(R, i, j):
    """d C_ij / d(α, β, γ, φ, θ, ψ) at 0 of C = euler(α, β, γ) R euler(φ, θ, ψ): A7 linearised numerically."""
    h = 1e-4
    grad = np.zeros(6)
    for n in range(6):
        d = np.zeros(6)
        d[n] = h
        plus = euler213_to_matrix(d[:3]) @ R @ euler213_to_matrix(d[3:])
        minus = euler213_to_matrix(-d[:3]) @ R @ euler213_to_matrix(-d[3:])
        grad[n] = (plus[i, j] - minus[i, j]) / (2 * np.radians(h))
    return grad


@pytest.mark.parametrize("angle", [-45.0, 5.0, 30.0, 137.0])
def test_a10_rows_are_a7_linearised_including_a9_fixed(angle):
    """Every row (paper's and the extra ones) equals A7's first-order term, so A9's [3,2] typo is read as ω."""
    for rows_fn, R in ((a10_rows_main, Rz(angle)), (a10_rows_aux, Rx(angle))):
        rows, rhs, labels = rows_fn(angle, R, entries="all")
        for row, b, label in zip(rows, rhs, labels):
            i, j = int(label[0]) - 1, int(label[1]) - 1
            np.testing.assert_allclose(row, _first_order(R, i, j), atol=1e-7)
            assert b == pytest.approx(0.0, abs=1e-15)                  # C = R at zero angles: nothing left


def test_a10_paper_rows_have_rank_two_per_view_and_extra_entries_add_one():
    for rows_fn in (a10_rows_main, a10_rows_aux):
        assert np.linalg.matrix_rank(rows_fn(20.0, np.eye(3))[0]) == 2
        assert np.linalg.matrix_rank(rows_fn(20.0, np.eye(3), entries="all")[0]) == 3


# --- recovery on exact poses: the small-angle error -----------------------------------

def _predicted_small_angle_error(euler_t_w, euler_z_b, poses=POSES):
    """What A10 must get wrong on exact poses: the least-squares projection of the terms A7 drops.

    Built from the numerically linearised A7 (not the module's rows): rows J, exact entries C_ij,
    dropped = C_ij - R_ij - J x_true, error = lstsq(J, dropped), degrees.
    """
    x = np.radians(np.r_[euler_t_w, euler_z_b])
    A, b = [], []
    main_entries, aux_entries = [(2, 0), (2, 1), (0, 2), (1, 2)], [(0, 1), (0, 2), (1, 0), (2, 0)]
    for main, aux in poses["z"]:
        for pure, R, entries in ((aux == 0.0, Rz(main), main_entries), (main == 0.0, Rx(aux), aux_entries)):
            if not pure:
                continue
            C = euler213_to_matrix(euler_t_w) @ R @ euler213_to_matrix(euler_z_b)
            for i, j in entries:
                J = _first_order(R, i, j)
                A.append(J)
                b.append(C[i, j] - R[i, j] - J @ x)
    return np.degrees(np.linalg.lstsq(np.array(A), np.array(b), rcond=None)[0])


def test_tiny_angles_recover_truth_to_second_order():
    """Angles of 0.01..0.05°: the dropped terms are ~ε² = 4e-5° for ε = 0.05°; recovery to 1e-4°, 1e-3 mm."""
    views = make_views(TINY_T_W, TINY_Z_B)
    sol = solve_paper(views, GAUGE_H)
    eps_rad = np.radians(0.05)
    sa = small_angle_errors(sol, TINY_T_W, TINY_Z_B)
    assert np.abs(sa).max() < np.degrees(eps_rad ** 2)                 # measured 1.8e-5°
    np.testing.assert_allclose(sa, _predicted_small_angle_error(TINY_T_W, TINY_Z_B), atol=1e-9)
    rot, pos = worst(errors(sol, TINY_T_W, TINY_Z_B))
    assert rot < 1e-4                                                   # measured 2e-5°
    assert pos < 1e-3                                                   # measured 1e-4 mm
    assert sol.warnings == []
    assert sol.gauge_used == "mount_height_mm" and sol.mount_height_mm == H


def test_paper_angles_error_is_the_small_angle_approximation_alone():
    """At Table 3's angles, exact poses: the chain's whole error is A10's dropped second-order terms.

    Measured (and asserted): C_z^b off by 0.0080° (φ by -0.0079°), C_t^w by 0.0012°, C_x^b and
    C_y^b by 0.0012° (they inherit C_t^w's error), positions by <= 0.005 mm.
    """
    sol = solve_paper(make_views(), GAUGE_H)
    sa = small_angle_errors(sol, PAPER_T_W, PAPER_Z_B)
    predicted = _predicted_small_angle_error(PAPER_T_W, PAPER_Z_B)
    np.testing.assert_allclose(sa, predicted, atol=1e-9)
    assert sa[3] == pytest.approx(-0.00788, abs=5e-5)                  # φ of C_z^b
    errs = errors(sol)
    assert errs["C_z_b"] == pytest.approx(0.00803, rel=0.02)
    assert errs["C_t_w"] == pytest.approx(0.00120, rel=0.02)
    assert errs["C_x_b"] == pytest.approx(errs["C_t_w"], rel=0.02)
    assert errs["C_y_b"] == pytest.approx(errs["C_t_w"], rel=0.02)
    rot, pos = worst(errs)
    assert 1e-3 < rot < 0.01                                           # not zero: the method's own error
    assert 1e-3 < pos < 0.01                                           # measured 0.0050 mm (r_bx)


def test_small_angle_error_scales_with_angle_squared():
    """Scaling every small angle by 0.1 scales A10's error by 0.01: it is second order."""
    big = small_angle_errors(solve_paper(make_views(), GAUGE_H), PAPER_T_W, PAPER_Z_B)
    t10, z10 = tuple(np.array(PAPER_T_W) / 10), tuple(np.array(PAPER_Z_B) / 10)
    small = small_angle_errors(solve_paper(make_views(t10, z10), GAUGE_H), t10, z10)
    ratio = np.linalg.norm(big) / np.linalg.norm(small)
    assert 90 < ratio < 110


def test_misaligned_turntable_error_grows():
    """C_t^w at (2, -3, 4.5)°, the paper-misaligned scenario: 0.11° and 0.46 mm instead of 0.001° and 0.005 mm."""
    at_paper = errors(solve_paper(make_views(), GAUGE_H))
    sol = solve_paper(make_views(MISALIGNED_T_W), GAUGE_H)
    errs = errors(sol, MISALIGNED_T_W)
    assert errs["C_t_w"] == pytest.approx(0.1148, rel=0.02)           # 0.0012° at the paper's angles
    for k in ("C_t_w", "C_x_b", "C_y_b", "r_wt_w", "r_bx_b", "r_by_b"):
        assert errs[k] > 50 * at_paper[k], k
    rot, pos = worst(errs)
    assert rot > 4 * worst(at_paper)[0] and rot > 0.1                 # 0.115° against 0.008°
    assert pos > 50 * worst(at_paper)[1] and pos > 0.3                # 0.39 mm against 0.005 mm
    assert any("alignment bound" in w for w in sol.warnings)


# --- gauges ---------------------------------------------------------------------------

@pytest.mark.parametrize("angles, tol_mm", [((TINY_T_W, TINY_Z_B), 2e-5), ((PAPER_T_W, PAPER_Z_B), 3e-4),
                                             ((MISALIGNED_T_W, PAPER_Z_B), 0.05)])
def test_both_gauges_agree_on_exact_data(angles, tol_mm):
    """Same r_wt^w (to 1e-12 mm) and rotations; h and r_bk^b differ only by what A10's small-angle
    error of C_t^w makes of the two gauges (measured 7.5e-6, 1.2e-4 and 0.032 mm)."""
    euler_t_w, euler_z_b = angles
    views = make_views(euler_t_w, euler_z_b)
    b_z = body_origin_in_world(euler213_to_matrix(euler_t_w), R_WT_W, H)[2]
    with_h = solve_paper(views, Gauge(mount_height_mm=H))
    with_bz = solve_paper(views, Gauge(body_origin_world_z_mm=b_z))
    assert with_bz.gauge_used == "body_origin_world_z_mm"
    assert with_bz.r_wb_w[2] == b_z
    assert with_bz.mount_height_mm == pytest.approx(H, abs=tol_mm)
    np.testing.assert_allclose(with_h.r_wt_w, with_bz.r_wt_w, atol=1e-9)
    np.testing.assert_allclose(with_h.r_wb_w, with_bz.r_wb_w, atol=tol_mm)
    for k in CAMERAS:
        np.testing.assert_allclose(with_h.r_bk_b[k], with_bz.r_bk_b[k], atol=tol_mm)
        np.testing.assert_allclose(with_h.C_k_b[k], with_bz.C_k_b[k], atol=1e-12)


def test_caliper_gauge_derives_h():
    b_z = body_origin_in_world(euler213_to_matrix(TINY_T_W), R_WT_W, H)[2]
    sol = solve_paper(make_views(TINY_T_W, TINY_Z_B), Gauge(body_origin_world_z_mm=b_z))
    assert sol.mount_height_mm == pytest.approx(H, abs=1e-4)
    assert worst(errors(sol, TINY_T_W, TINY_Z_B))[1] < 1e-3


# --- noise ----------------------------------------------------------------------------

def test_noisy_zhang_poses_stay_close():
    """0.01° and 0.05 mm (1σ per axis) on every Zhang pose, 40 trials.

    Measured (200 trials): rotations 0.056° mean, positions 0.32 mm mean. The chain amplifies
    rotation noise about six times, mostly into γ and ψ, which A10 separates only through
    sin ω · γ with ω <= 5° (with ω up to 20° the amplification drops about fourfold).
    """
    rng = np.random.default_rng(2017)
    rots, poss = [], []
    for _ in range(40):
        sol = solve_paper(make_views(rng=rng, sigma_deg=0.01, sigma_mm=0.05), GAUGE_H)
        rot, pos = worst(errors(sol))
        rots.append(rot)
        poss.append(pos)
    assert np.mean(rots) < 0.1 and np.max(rots) < 0.4
    assert np.mean(poss) < 0.6 and np.max(poss) < 2.0


# --- kinematics, inputs, warnings -----------------------------------------------------

def test_other_kinematics_for_general_poses():
    views = make_views(kinematics=Kinematics.OUTER_MAIN_Z)
    right = errors(solve_paper(views, GAUGE_H, kinematics="outer-main-z/inner-aux-x"))
    wrong = errors(solve_paper(views, GAUGE_H))
    assert worst(right)[0] < 0.01 and worst(right)[1] < 0.01
    assert wrong["C_x_b"] > 1.0


def test_views_from_opencv_extrinsics():
    views = make_views(TINY_T_W, TINY_Z_B)
    again = [ZhangView.from_rvec_tvec(v.frame_id, v.camera_id, v.main_deg, v.aux_deg, *pose_to_rvec_tvec(v.C_k_w, v.r_wk_w))
             for v in views]
    a, b = solve_paper(views, GAUGE_H), solve_paper(again, GAUGE_H)
    np.testing.assert_allclose(a.r_bk_b["x"], b.r_bk_b["x"], atol=1e-9)
    np.testing.assert_allclose(a.C_t_w, b.C_t_w, atol=1e-12)


def test_general_poses_of_reference_camera_are_left_out_of_a10_with_a_warning():
    poses = dict(POSES)
    poses["z"] = POSES["z"] + [(10.0, 3.0)]
    sol = solve_paper(make_views(TINY_T_W, TINY_Z_B, poses), GAUGE_H)
    assert any("left out of A10" in w and "z-11" in w for w in sol.warnings)
    assert "z-11" not in sol.diagnostics["views_used"]["A10_main"] + sol.diagnostics["views_used"]["A10_aux"]
    assert "z-11" in sol.diagnostics["views_used"]["A15"]
    assert worst(errors(sol, TINY_T_W, TINY_Z_B))[1] < 1e-3


def test_readings_within_tolerance_count_as_pure():
    poses = dict(POSES)
    poses["z"] = [(m, 0.001) for m, a in POSES["z"] if a == 0.0] + [(-0.002, a) for m, a in POSES["z"] if a != 0.0]
    sol = solve_paper(make_views(TINY_T_W, TINY_Z_B, poses), GAUGE_H)
    assert len(sol.diagnostics["views_used"]["A10_main"]) == 7
    assert worst(errors(sol, TINY_T_W, TINY_Z_B))[0] < 5e-3           # the ignored 0.001..0.002° cost 0.0018°


def test_all_entries_option_runs_close_to_paper_rows():
    a = solve_paper(make_views(), GAUGE_H)
    b = solve_paper(make_views(), GAUGE_H, a10_entries="all")
    assert rot_err_deg(a.C_t_w, b.C_t_w) < 1e-4
    assert b.diagnostics["a10_entries"] == "all"


# --- refusals -------------------------------------------------------------------------

def _without(camera, keep):
    poses = dict(POSES)
    poses[camera] = [p for p in POSES[camera] if keep(*p)]
    return make_views(TINY_T_W, TINY_Z_B, poses)


def test_refuses_without_views():
    with pytest.raises(PaperMethodError, match="no views"):
        solve_paper([], GAUGE_H)


def test_refuses_without_gauge():
    with pytest.raises(PaperMethodError, match="no gauge"):
        solve_paper(make_views(), None)
    both = Gauge.model_construct(mount_height_mm=H, body_origin_world_z_mm=-576.9)
    with pytest.raises(PaperMethodError, match="exactly one"):
        solve_paper(make_views(), both)


def test_refuses_a_camera_without_views():
    views = [v for v in make_views() if v.camera_id != "z"]
    with pytest.raises(PaperMethodError, match=r"\['z'\] have no views"):
        solve_paper(views, GAUGE_H)
    views = [v for v in make_views() if v.camera_id != "y"]
    with pytest.raises(PaperMethodError, match=r"\['y'\] have no views"):
        solve_paper(views, GAUGE_H, cameras=["x", "y", "z"])


def test_refuses_fewer_than_two_distinct_main_readings():
    # only the zero pose among the Z_t views
    with pytest.raises(PaperMethodError, match="about Z_t alone.*2 distinct"):
        solve_paper(_without("z", lambda m, a: m == 0.0), GAUGE_H)
    # 0° and 360° are one reading
    poses = dict(POSES)
    poses["z"] = [(0.0, 0.0), (360.0, 0.0)] + [p for p in POSES["z"] if p[1] != 0.0]
    with pytest.raises(PaperMethodError, match="2 distinct"):
        solve_paper(make_views(TINY_T_W, TINY_Z_B, poses), GAUGE_H)


def test_refuses_without_an_aux_rotation():
    # no X_t view at all (drop the zero pose too)
    with pytest.raises(PaperMethodError, match="about X_t alone"):
        solve_paper(_without("z", lambda m, a: a == 0.0 and m != 0.0), GAUGE_H)
    # the zero pose only: ω = 0 gives γ + ψ, never γ and ψ apart
    with pytest.raises(PaperMethodError, match="ω ≠ 0"):
        solve_paper(_without("z", lambda m, a: a == 0.0), GAUGE_H)


def test_minimal_capture_is_three_reference_views():
    """Zero pose, one Ω ≠ 0 and one ω ≠ 0 suffice (and 0° with 180° for ω, the degenerate alternative)."""
    poses = dict(POSES)
    poses["z"] = [(0.0, 0.0), (30.0, 0.0), (0.0, 5.0)]
    sol = solve_paper(make_views(TINY_T_W, TINY_Z_B, poses), GAUGE_H)
    assert sol.diagnostics["a10_rank"] == 6
    assert worst(errors(sol, TINY_T_W, TINY_Z_B))[0] < 1e-3
    poses["z"] = [(0.0, 0.0), (30.0, 0.0), (0.0, 180.0)]
    assert solve_paper(make_views(TINY_T_W, TINY_Z_B, poses), GAUGE_H).diagnostics["a10_rank"] == 6
