"""Capture planning (solver/planning.py) on the simulator's scenarios (simulators/scene.py).

Also the scenarios themselves: the numbers of ../shared/design/SCENARIO.md (the paper's
Tables 2, 3 and 4), the random ones, and their truth as a result document.
plan_camera takes about 0.4 s for cameras X and Y, so plans are computed once per module.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from simulators.scene import load_scenario
from solver.dataset import ResultDocument
from solver.frames import body_origin_in_world, euler213_to_matrix, matrix_to_euler213
from solver.planning import board_view, order_for_travel, plan_camera, possible_views

CAMERAS = ("x", "y", "z")
TABLE3_R_WT_W = (34.0949, -128.9281, -684.7134)


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="module")
def geometry(paper):
    return paper.geometry()


@pytest.fixture(scope="module")
def plans(geometry):
    return {c: plan_camera(geometry, c) for c in CAMERAS}


OTHER_SCENARIOS = [("paper-misaligned", 0), ("random", 1), ("random", 2), ("random", 3)]


@pytest.fixture(scope="module", params=OTHER_SCENARIOS, ids=lambda p: f"{p[0]}-{p[1]}")
def other(request):
    name, seed = request.param
    scenario = load_scenario(name, seed)
    geometry = scenario.geometry()
    return scenario, geometry, {c: plan_camera(geometry, c) for c in CAMERAS}


def _travel_s(readings, start=(0.0, 0.0), speed=(20.0, 20.0)):
    total, here = 0.0, start
    for r in readings:
        total += max(abs(r[0] - here[0]) / speed[0], abs(r[1] - here[1]) / speed[1])
        here = r
    return total


# --- plans on the paper station --------------------------------------------------------

def _check_plan(geometry, plan, camera_id, count=11):
    assert plan.camera_id == camera_id
    assert len(plan.readings_deg) == count
    assert len(set(plan.readings_deg)) == count, "readings repeat"
    lo, hi = geometry.aux_limits_deg
    mlo, mhi = geometry.main_limits_deg
    for main, aux in plan.readings_deg:
        assert lo <= aux <= hi
        assert mlo <= main <= mhi
        view = board_view(geometry, camera_id, main, aux)
        assert view.visible, (camera_id, main, aux, view)
        assert view.margin_px >= 40.0
    assert board_view(geometry, camera_id, *plan.facing_deg).visible


@pytest.mark.parametrize("camera_id", CAMERAS)
def test_paper_plans_are_valid(geometry, plans, camera_id):
    _check_plan(geometry, plans[camera_id], camera_id)


@pytest.mark.parametrize("camera_id", CAMERAS)
def test_plans_are_axis_pure_sweeps_through_the_facing_pose(plans, camera_id):
    plan = plans[camera_id]
    m0, a0 = plan.facing_deg
    for main, aux in plan.readings_deg:
        assert main == m0 or aux == a0, (main, aux)
    # Both axes are swept.
    assert len({m for m, a in plan.readings_deg if a == a0}) >= 2
    assert len({a for m, a in plan.readings_deg if m == m0 and a != a0}) >= 2


def test_camera_z_gets_pure_main_and_pure_aux_rotations(plans):
    plan = plans["z"]
    assert plan.facing_deg == (0.0, 0.0)
    pure_main = {m for m, a in plan.readings_deg if a == 0.0 and m != 0.0}
    pure_aux = {a for m, a in plan.readings_deg if m == 0.0 and a != 0.0}
    assert len(pure_main) >= 2 and len(pure_aux) >= 2
    assert any(m > 0 for m in pure_main) and any(m < 0 for m in pure_main)
    assert any(a > 0 for a in pure_aux) and any(a < 0 for a in pure_aux)
    assert all(m == 0.0 or a == 0.0 for m, a in plan.readings_deg)


@pytest.mark.parametrize("camera_id", ["x", "y"])
def test_cameras_x_y_face_the_board(geometry, plans, camera_id):
    plan = plans[camera_id]
    assert plan.facing_deg != (0.0, 0.0)  # neither sees the board at the zero pose
    assert not board_view(geometry, camera_id, 0.0, 0.0).visible
    view = board_view(geometry, camera_id, *plan.facing_deg)
    assert view.visible and view.obliquity_deg < 30.0
    # The optic axis in the world points at the board (+Z_w), from the -Z_w side.
    C_k_w, r_wk_w = geometry.camera_pose(camera_id, *plan.facing_deg)
    assert C_k_w[:, 2] @ [0.0, 0.0, 1.0] > np.cos(np.radians(30.0))
    assert r_wk_w[2] < 0.0


def test_board_view_at_the_zero_pose_for_camera_z(geometry):
    view = board_view(geometry, "z", 0.0, 0.0)
    assert view.visible and view.obliquity_deg < 2.0
    assert 0.1 < view.area_fraction < 0.5
    # A stricter margin than the board allows turns it invisible.
    assert not board_view(geometry, "z", 0.0, 0.0, margin_px=view.margin_px + 1.0).visible
    # Tipped by 90° about X_t it looks along the board plane: no view.
    away = board_view(geometry, "z", 0.0, 90.0)
    assert not away.visible


# --- the board shift of paper.toml ----------------------------------------------------

def test_paper_board_shift_is_needed(paper):
    table3 = paper.model_copy(update={"turntable": paper.turntable.model_copy(update={"r_wt_w_mm": TABLE3_R_WT_W})})
    g3 = table3.geometry()
    sweep = np.arange(-45.0, 45.0 + 1e-9, 2.5)
    assert not all(board_view(g3, "z", m, 0.0).visible for m in sweep)
    assert not board_view(g3, "z", 0.0, 0.0).visible  # SCENARIO.md: not even at the zero pose
    # With the shift recorded in paper.toml it is: ±45° of main at aux 0 and ±5° of aux.
    g = paper.geometry()
    assert all(board_view(g, "z", m, 0.0).visible for m in sweep)
    assert all(board_view(g, "z", 0.0, a).visible for a in np.arange(-5.0, 5.0 + 1e-9, 0.5))


def test_paper_board_shift_is_recorded(paper):
    shift = np.subtract(paper.turntable.r_wt_w_mm, TABLE3_R_WT_W)
    np.testing.assert_allclose(shift, (19.0, 154.0, 0.0), atol=1e-9)  # in the board plane
    assert "(-19, -154)" in paper.note and "34.0949, -128.9281, -684.7134" in paper.note


# --- travel order ---------------------------------------------------------------------

def test_order_for_travel_is_a_shorter_permutation(plans):
    readings = [r for c in CAMERAS for r in plans[c].readings_deg]
    rng = np.random.default_rng(4)
    for _ in range(5):
        shuffled = [readings[i] for i in rng.permutation(len(readings))]
        ordered = order_for_travel(shuffled)
        assert sorted(ordered) == sorted(shuffled) and len(ordered) == len(shuffled)
        assert _travel_s(ordered) <= _travel_s(shuffled)


def test_order_for_travel_small_cases():
    assert order_for_travel([]) == []
    assert order_for_travel([(30.0, 0.0), (10.0, 0.0), (20.0, 0.0)]) == [(10.0, 0.0), (20.0, 0.0), (30.0, 0.0)]
    assert order_for_travel([(30.0, 0.0), (10.0, 0.0)], start=(40.0, 0.0)) == [(30.0, 0.0), (10.0, 0.0)]
    # Both axes move at once: a move costs the longer axis time, so speeds weigh the axes.
    readings = [(10.0, 0.0), (0.0, 5.0)]
    assert order_for_travel(readings, speed_deg_s=(20.0, 20.0))[0] == (0.0, 5.0)
    assert order_for_travel(readings, speed_deg_s=(20.0, 1.0))[0] == (10.0, 0.0)
    assert order_for_travel([(10.0, 10.0), (12.0, 0.0)])[0] == (10.0, 10.0)  # diagonal moves are free


def test_order_for_travel_is_near_optimal_on_a_small_set(plans):
    # Not a promise of the greedy order in general; on camera Z's 1-D sweeps from the zero pose
    # it should be within a factor 2 of the best order.
    readings = plans["z"].readings_deg[:7]
    best = min(_travel_s(p) for p in itertools.permutations(readings))
    assert _travel_s(order_for_travel(readings)) <= 2 * best + 1e-9


# --- other scenarios ------------------------------------------------------------------

@pytest.mark.parametrize("camera_id", CAMERAS)
def test_planning_works_on_other_scenarios(other, camera_id):
    scenario, geometry, plans = other
    _check_plan(geometry, plans[camera_id], camera_id, count=scenario.capture.turntable_frames)


def test_camera_z_faces_at_zero_on_other_scenarios(other):
    _, _, plans = other
    assert plans["z"].facing_deg == (0.0, 0.0)


# --- failures -------------------------------------------------------------------------

def test_camera_that_never_sees_the_board_raises(paper):
    # Camera Z turned to look down (-Z_b): the auxiliary axis (±95°) can never bring it to the board.
    z = paper.camera("z")
    blind = z.model_copy(update={"id": "down", "euler_213_deg": (180.0 + z.euler_213_deg[0], *z.euler_213_deg[1:])})
    geometry = paper.model_copy(update={"cameras": [*paper.cameras, blind]}).geometry()
    assert geometry.cameras["down"].C_k_b[:, 2] @ [0, 0, -1] > 0.99
    with pytest.raises(ValueError, match="'down'"):
        plan_camera(geometry, "down")


def test_tiny_sensor_raises(paper):
    z = paper.camera("z").model_copy(update={"width": 64, "height": 48})
    geometry = paper.model_copy(update={"cameras": [z]}).geometry()
    with pytest.raises(ValueError, match="'z'"):
        plan_camera(geometry, "z", margin_px=40.0)


def test_plan_respects_restricted_main_limits(geometry):
    # Was a bug (fixed): plan_camera / find_facing_pose (solver/planning.py) ignore StationGeometry.main_limits_deg
    # when they look for the facing pose (always main -180..180), and wrap_main then folds every
    # reading into (-180, 180] whatever the limits. With main limits (-100, 100) camera Y's plan
    # still faces at main -179 (outside the limits) instead of raising ValueError or staying inside.
    limited = dataclasses.replace(geometry, main_limits_deg=(-100.0, 100.0))
    try:
        plan = plan_camera(limited, "y")
    except ValueError:
        return  # acceptable: no view within the limits
    lo, hi = limited.main_limits_deg
    assert all(lo <= m <= hi for m, _ in plan.readings_deg), plan.readings_deg


def test_plan_uses_the_whole_main_range(geometry):
    # Was a bug (fixed): same cause as above. With main limits (0, 360) camera X faces at main -90 (the same
    # physical angle as 270, inside the limits); the main sweep then stops at once because
    # -90 ± 0.5 is outside, so the plan has 6 readings instead of 11, and all of them are at
    # main -90, outside the limits.
    limited = dataclasses.replace(geometry, main_limits_deg=(0.0, 360.0))
    plan = plan_camera(limited, "x")
    assert all(0.0 <= m <= 360.0 for m, _ in plan.readings_deg), plan.readings_deg
    assert len(plan.readings_deg) == 11


def test_sweeps_never_cross_the_main_axis_seam(plans):
    """Readings stay contiguous with the facing pose: no 360° jump inside a camera's sweep."""
    for plan in plans.values():
        mains = sorted(m for m, _ in plan.readings_deg)
        assert max(np.diff(mains), default=0.0) < 90.0

def test_load_scenarios():
    assert load_scenario("paper").name == "paper"
    assert load_scenario("paper-misaligned").name == "paper-misaligned"
    assert load_scenario("random", seed=1).name == "random-1"


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(ValueError) as err:
        load_scenario("lunar-base")
    message = str(err.value)
    assert "lunar-base" in message and "paper" in message and "random" in message


def test_random_scenario_is_deterministic_per_seed():
    a, b, c = load_scenario("random", 1), load_scenario("random", 1), load_scenario("random", 2)
    assert a.model_dump() == b.model_dump()
    assert a.model_dump() != c.model_dump()
    assert a.cameras[0].fx != c.cameras[0].fx
    assert a.turntable.r_wt_w_mm != c.turntable.r_wt_w_mm


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 7])
def test_random_scenario_stays_near_the_paper(paper, seed):
    r = load_scenario("random", seed)
    for cam, base in zip(r.cameras, paper.cameras):
        assert cam.id == base.id
        assert abs(cam.fx / base.fx - 1) <= 0.05
        assert np.all(np.abs(np.subtract(cam.euler_213_deg, base.euler_213_deg)) <= 2.0)
        assert np.all(np.abs(np.subtract(cam.r_bk_b_mm, base.r_bk_b_mm)) <= 15.0)
    assert np.all(np.abs(r.turntable.euler_213_deg) <= 0.5)
    assert 80.0 <= r.turntable.mount_height_mm <= 140.0


@pytest.mark.parametrize("name, seed", [("paper", 0), ("paper-misaligned", 0), ("random", 1)])
def test_truth_result_is_a_valid_result_document(name, seed):
    scenario = load_scenario(name, seed)
    doc = scenario.truth_result()
    assert isinstance(doc, ResultDocument)
    again = ResultDocument.model_validate_json(doc.model_dump_json())
    assert again == doc
    assert doc.format == "mfns-result/1" and doc.method == "truth"
    assert set(doc.cameras) == set(CAMERAS)
    for cam in scenario.cameras:
        result = doc.cameras[cam.id]
        C = np.asarray(result.rotation_cam_to_body)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(C, euler213_to_matrix(result.euler_213_deg), atol=1e-15)
        np.testing.assert_allclose(matrix_to_euler213(C, cam.euler_213_deg), cam.euler_213_deg, atol=1e-9)
        assert result.position_in_body_mm == cam.r_bk_b_mm
        assert result.intrinsics.fx == cam.fx and result.intrinsics.dist == cam.dist
    tt = scenario.turntable
    np.testing.assert_allclose(doc.turntable.rotation_tt_to_world, euler213_to_matrix(tt.euler_213_deg), atol=1e-15)
    assert doc.turntable.origin_in_world_mm == tt.r_wt_w_mm
    np.testing.assert_allclose(doc.body_origin_in_world_mm,
                               body_origin_in_world(tt.C_t_w, tt.r_wt_w, tt.mount_height_mm), atol=1e-12)
    assert doc.gauge.mount_height_mm == tt.mount_height_mm


def test_scenario_camera_pose_is_the_geometry_pose(paper, geometry):
    for cid in CAMERAS:
        C1, r1 = paper.camera_pose(cid, 33.0, -12.0)
        C2, r2 = geometry.camera_pose(cid, 33.0, -12.0)
        np.testing.assert_array_equal(C1, C2)
        np.testing.assert_array_equal(r1, r2)


# SCENARIO.md, from the paper's Table 2 (intrinsics), Table 3 (installation, turntable), Table 4.
TABLE2 = {
    "x": (1599.26136, 1599.93302, 632.61591, 522.17870, (-0.13013, 0.28701, -0.00040, -0.00004, 0.0)),
    "y": (1605.35286, 1603.54359, 619.71227, 505.99361, (-0.11276, 0.01776, -0.00031, 0.00057, 0.0)),
    "z": (1611.21596, 1610.79607, 649.51210, 531.29472, (-0.10481, 0.15881, -0.00137, 0.00184, 0.0)),
}
TABLE3 = {
    "x": ((-0.5788, -90.3523, 0.0395), (76.1319, -36.8373, 78.8949)),
    "y": ((90.1636, -0.5501, 0.1925), (-32.5004, 75.7149, 76.9967)),
    "z": ((-0.1076, -0.7211, 1.1690), (34.1604, 30.8251, 119.7096)),
}
TABLE4 = [
    (487.4734, -720.0265, 240.8359), (-51.2618, -737.6155, 164.7393), (-366.1525, -711.8317, 131.2681),
    (-458.8302, -215.2964, -69.2627), (-454.6380, 410.3959, -60.6549), (-117.4392, 296.0537, 83.0754),
    (182.4478, 279.1964, 143.2510), (481.8346, 252.9609, 217.5775), (647.3834, -127.6167, 178.7407),
    (-122.5798, -44.9064, 562.5394),
]


@pytest.mark.parametrize("name", ["paper", "paper-misaligned"])
def test_scenario_holds_the_papers_numbers(name):
    s = load_scenario(name)
    assert s.camera_ids == list(CAMERAS)
    for cid in CAMERAS:
        cam = s.camera(cid)
        fx, fy, cx, cy, dist = TABLE2[cid]
        assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.skew) == (fx, fy, cx, cy, 0.0)
        assert cam.dist == dist
        assert (cam.width, cam.height) == (1280, 1024)
        assert cam.euler_213_deg == TABLE3[cid][0]
        assert cam.r_bk_b_mm == TABLE3[cid][1]
    assert s.turntable.mount_height_mm == 107.80
    assert s.turntable.accuracy_arcsec == 8.0
    assert s.turntable.kinematics.value == "outer-aux-x/inner-main-z"
    assert s.corner_noise_px == 0.1
    assert [b.id for b in s.beacons] == list(range(10))
    assert [b.position_mm for b in s.beacons] == TABLE4
    assert s.beacon_sigma_mm == 0.3963
    assert s.capture.turntable_frames == 11 and s.capture.free_frames == 10  # 21 images per camera
    # The board: 12 x 9 squares of 15 mm, an even x odd count.
    assert s.board.inner_corners == (11, 8) and s.board.square_mm == 15.0
    squares = (s.board.inner_corners[0] + 1, s.board.inner_corners[1] + 1)
    assert (squares[0] % 2) != (squares[1] % 2)


def test_paper_turntable_is_table3(paper):
    assert paper.turntable.euler_213_deg == (-0.0110, 0.1263, 0.0861)
    # With Table 3's r_wt^w, the body origin is SCENARIO.md's r_wb^w ≈ (33.86, -128.95, -576.91).
    tt = paper.turntable
    r_wb = body_origin_in_world(tt.C_t_w, np.asarray(TABLE3_R_WT_W), tt.mount_height_mm)
    np.testing.assert_allclose(r_wb, (33.86, -128.95, -576.91), atol=0.01)


def test_paper_misaligned_differs_only_in_C_t_w(paper):
    mis = load_scenario("paper-misaligned")
    assert all(2.0 <= abs(a) <= 5.0 for a in mis.turntable.euler_213_deg)
    assert mis.cameras == paper.cameras
    assert mis.turntable.r_wt_w_mm == paper.turntable.r_wt_w_mm
    assert mis.board == paper.board and mis.beacons == paper.beacons


def test_board_outline(paper):
    outline = paper.board.outline_w()
    s = paper.board.square_mm
    np.testing.assert_array_equal(outline, [[-s, -s, 0], [11 * s, -s, 0], [11 * s, 8 * s, 0], [-s, 8 * s, 0]])
    spec = paper.board.spec
    assert spec.inner_corners == (11, 8) and spec.square_mm == s and spec.origin_square == "black"


@pytest.mark.parametrize("name,seed", [("paper", 0), ("random", 1)])
def test_possible_views_never_rule_out_a_view_board_view_accepts(name, seed):
    """The vectorised pre-filter the planners use before board_view: every reading at which a
    camera sees the whole board (margin 40 px, the truth's distortion) passes it, and it spares
    board_view most of a 5° grid over one turn and the aux limits."""
    g = load_scenario(name, seed).geometry()
    grid = np.array([(m, a) for m in np.arange(-180.0, 180.0, 5.0) for a in np.arange(-95.0, 95.1, 5.0)])
    for cid in CAMERAS:
        possible = possible_views(g, cid, grid)
        visible = np.array([board_view(g, cid, m, a).visible for m, a in grid])
        assert visible.any() and not (visible & ~possible).any(), cid
        assert possible.mean() < 0.5, (cid, possible.mean())
