"""Technician guidance (procedures/guidance.py) against the simulated lab's truth.

Levelling and laser alignment are driven against simulators/lab.py as a technician would
(read, turn, read again) and judged on the lab's true C_t^w; the laser trace end to end goes
through the renderer, the board detector and the spot finder. Coverage follows ROS
camera_calibration's formulas; verification re-predicts simulated turntable frames.
Frames and units as ../shared/design/CONVENTIONS.md: mm, degrees, OpenCV pixels.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.accelerometer import SpecificForce, Tilt, tilt
from procedures import guidance as g
from simulators.capture import free_board_poses, simulated_corners
from simulators.lab import Lab
from simulators.render import Renderer, add_gaussian_spot
from simulators.scene import load_scenario
from solver.dataset import Gauge, ResultDocument
from solver.detection import Detection, detect_board
from solver.frames import C_b_t, matrix_to_euler213, rvec_tvec_to_pose

ARCSEC = 1.0 / 3600.0


# --- helpers ---------------------------------------------------------------------------------

def read_tilts(lab: Lab, aux_deg: float = 0.0) -> tuple[Tilt, Tilt]:
    """What the technician reads: the accelerometer on the mounting surface (main 0, aux
    ``aux_deg``), then on the board's back, both through the driver's tilt()."""
    lab.place_accelerometer("turntable")
    surface = tilt(SpecificForce(*lab.specific_force(0.0, aux_deg)))
    lab.place_accelerometer("board")
    board = tilt(SpecificForce(*lab.specific_force(0.0, aux_deg)))
    return surface, board


def level(lab: Lab, tolerance_arcsec: float = 5.0, max_iterations: int = 6) -> list[g.LevellingGuidance]:
    """Read and turn until the guidance says level; every guidance given, last one level."""
    history = []
    for _ in range(max_iterations):
        guidance = g.levelling_guidance(*read_tilts(lab), tolerance_arcsec)
        history.append(guidance)
        if guidance.within_tolerance:
            return history
        lab.turn_board(guidance.turn_deg, about="board")
    raise AssertionError(f"not level after {max_iterations} turns: {history[-1]}")


def z_tilt_arcsec(lab: Lab) -> float:
    """Truth: the angle between Z_t and Z_w, arcsec (levelled means C_t^w e_z ∥ e_z)."""
    z = lab.C_t_w @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.atan2(math.hypot(z[0], z[1]), z[2])) * 3600.0


def yaw_deg(lab: Lab) -> float:
    return float(matrix_to_euler213(lab.C_t_w)[2])


@pytest.fixture(scope="module")
def misaligned():
    scenario = load_scenario("paper-misaligned")
    return scenario, Renderer(scenario)


def sweep(lab: Lab, renderer: Renderer, aux_deg, rng, camera_id: str = "z"):
    """An aux sweep at main 0 seen by camera ``camera_id``: per frame the spot measured on the
    board, the truth spot, the camera centre from the board's pose, and whether detection
    needed the spot inpainted."""
    scenario = renderer.scenario
    cam = scenario.camera(camera_id).pinhole
    measured, truth, centres, inpainted = [], [], [], 0
    for aux in aux_deg:
        spot_w = lab.laser_spot_w(0.0, aux)
        image = renderer.render(camera_id, *lab.camera_pose(camera_id, 0.0, aux), rng, laser_spot_w=spot_w)
        detection = detect_board(image, scenario.board.spec)
        if not detection.ok:  # the spot can hide a corner from the classic finder
            coarse = g.find_laser_spot(image)
            assert coarse is not None
            detection = detect_board(g.without_spot(image, coarse), scenario.board.spec)
            inpainted += 1
        assert detection.ok, detection.reason
        found = g.locate_spot_on_board(image, detection, scenario.board.spec, cam.K, cam.dist)
        assert found is not None
        spot, xy = found
        assert spot.confidence > 0.8
        measured.append(xy)
        truth.append(spot_w[:2])
        rvec, tvec = g.board_pose(detection, cam.K, cam.dist, exclude_near_px=spot.uv)
        centres.append(rvec_tvec_to_pose(rvec, tvec)[1])
    return np.array(measured), np.array(truth), np.array(centres), inpainted


# --- 1. levelling ----------------------------------------------------------------------------

def test_levelling_figures_signs_and_instructions():
    # Board's +Y edge 43.2″ high: turn about X by -0.012°, lowering the +Y edge.
    lg = g.levelling_guidance(Tilt(0.0, 0.0), Tilt(0.012, 0.0), 5.0)
    assert lg.about_x_deg == pytest.approx(0.012) and lg.about_x_arcsec == pytest.approx(43.2)
    assert lg.turn_deg == pytest.approx((-0.012, 0.0, 0.0))
    assert not lg.within_tolerance and len(lg.instructions) == 2
    assert "about its X axis by -0.0120° (-43.2″): lower its +Y edge" in lg.instructions[0]
    # Board's +X edge low (positive about_y): turn about Y by a negative angle, raising it.
    lg = g.levelling_guidance(Tilt(0.001, 0.002), Tilt(0.001, 0.022), 5.0)
    assert lg.turn_deg == pytest.approx((0.0, -0.02, 0.0))
    assert "about its Y axis by -0.0200° (-72.0″): raise its +X edge" in lg.instructions[0]
    # Board minus surface: the same tilt on both is level.
    lg = g.levelling_guidance(Tilt(0.3, -0.2), Tilt(0.3 + 2 * ARCSEC, -0.2 + 2 * ARCSEC), 5.0)
    assert lg.within_tolerance and lg.tilt_arcsec == pytest.approx(2 * math.sqrt(2), rel=1e-6)
    assert lg.instruction.startswith("level")
    with pytest.raises(ValueError):
        g.levelling_guidance(Tilt(0, 0), Tilt(0, 0), 0.0)


def test_turning_the_board_as_told_moves_it_the_way_the_words_say():
    """'Lower its +Y edge' really lowers it: the +Y_w axis's height (Z_t) drops after the turn."""
    lab = Lab(load_scenario("paper"))
    lab.turn_board([0.5, -0.3, 0.0])  # +Y edge up, +X edge up
    lg = g.levelling_guidance(*read_tilts(lab), 5.0)
    assert "lower its +Y edge" in lg.instructions[0] and "lower its +X edge" in lg.instructions[1]
    before = lab.C_t_w.T  # columns: board axes in turntable coordinates
    lab.turn_board(lg.turn_deg)
    after = lab.C_t_w.T
    assert after[2, 1] < before[2, 1] and after[2, 0] < before[2, 0]


def test_levelling_the_misaligned_board_against_the_lab():
    lab = Lab(load_scenario("paper-misaligned"))  # C_t^w (2, -3, 4.5) deg
    assert z_tilt_arcsec(lab) > 3600
    history = level(lab, tolerance_arcsec=5.0)
    assert len(history) <= 3  # measured: 2 turns (12980″ -> 6.6″ -> 0.0″)
    assert history[-1].tilt_arcsec < 5.0
    assert z_tilt_arcsec(lab) < 5.0  # truth: Z_w ∥ Z_t
    # The figure is the truth to first order (second reading: a few arcsec).
    assert history[1].tilt_arcsec == pytest.approx(6.6, abs=0.5)
    # Levelling leaves the yaw: only psi remains, about 4.55°.
    assert abs(yaw_deg(lab) - 4.55) < 0.05


def test_levelling_is_relative_to_the_mounting_surface():
    """With the surface tilted (aux at 0.01°) the board ends parallel to the surface, not to gravity,
    up to the heading assumption's cost: the two sensor headings differ by the board's yaw ψ,
    which leaves surface tilt x sin ψ (36″ x sin 4.55° = 2.9″ here; nil on a level table)."""
    lab = Lab(load_scenario("paper-misaligned"))
    aux = 0.01
    for _ in range(6):
        lg = g.levelling_guidance(*read_tilts(lab, aux), 2.0)
        if lg.within_tolerance:
            break
        lab.turn_board(lg.turn_deg)
    assert lg.within_tolerance
    board_normal_t = lab.C_t_w.T @ np.array([0.0, 0.0, 1.0])
    surface_normal_t = C_b_t(0.0, aux) @ np.array([0.0, 0.0, 1.0])
    angle = math.degrees(math.acos(min(1.0, float(board_normal_t @ surface_normal_t)))) * 3600
    heading_cost = aux * 3600 * abs(math.sin(math.radians(yaw_deg(lab))))
    assert heading_cost == pytest.approx(2.86, abs=0.05)
    assert angle < 2.0 + heading_cost
    assert angle == pytest.approx(heading_cost, abs=1.0)
    assert z_tilt_arcsec(lab) == pytest.approx(aux * 3600, abs=2.0 + heading_cost)


# --- 2. laser spot -----------------------------------------------------------------------------

def test_find_laser_spot_on_flat_backgrounds_saturated_or_not():
    for level_dn, peak_dn, expect_saturated in ((210.0, 229.5, True), (30.0, 150.0, False)):
        image = np.full((120, 160), level_dn)
        add_gaussian_spot(image, np.array([71.3, 52.8]), 3.0, peak_dn)
        image = np.clip(np.rint(image + np.random.default_rng(0).normal(0, 1.0, image.shape)), 0, 255).astype(np.uint8)
        image[5:40, 5:40] = 30  # some board: a black square in the corner
        spot = g.find_laser_spot(image)
        assert spot is not None
        assert spot.u_px == pytest.approx(71.3, abs=0.03) and spot.v_px == pytest.approx(52.8, abs=0.03)
        assert (spot.saturated_px > 10) == expect_saturated
        assert spot.confidence > 0.8 and spot.reference == "white"
        # 16-bit: the same picture scaled by 257.
        spot16 = g.find_laser_spot(image.astype(np.uint16) * 257)
        assert spot16.uv == pytest.approx(spot.uv, abs=1e-9)


def test_find_laser_spot_says_none_rather_than_guess():
    blank = np.full((100, 100), 200, dtype=np.uint8)
    assert g.find_laser_spot(blank) is None
    noisy = np.clip(200 + np.random.default_rng(1).normal(0, 2, (100, 100)), 0, 255).astype(np.uint8)
    assert g.find_laser_spot(noisy) is None
    two = np.full((100, 200), 150.0)
    add_gaussian_spot(two, np.array([50.0, 50.0]), 3.0, 100.0)
    add_gaussian_spot(two, np.array([150.0, 50.0]), 3.0, 100.0)
    two = np.rint(two).astype(np.uint8)
    assert g.find_laser_spot(two) is None  # two equal spots: ambiguous
    exclude = np.zeros(two.shape, dtype=bool)
    exclude[:, 100:] = True  # a known beacon on the right
    spot = g.find_laser_spot(two, exclude=exclude)
    assert spot is not None and spot.u_px == pytest.approx(50.0, abs=0.05)
    bright = np.full((100, 100), 150, dtype=np.uint8)
    bright[20:80, 20:80] = 255  # a large bright area is not a spot
    assert g.find_laser_spot(bright) is None


def test_spot_on_board_maps_a_pixel_through_the_detected_pose(misaligned):
    scenario, renderer = misaligned
    lab = Lab(scenario)
    cam = scenario.camera("z").pinhole
    C, r = lab.camera_pose("z", 0.0, 0.0)
    image = renderer.render("z", C, r, np.random.default_rng(3))
    detection = detect_board(image, scenario.board.spec)
    assert detection.ok
    for point in ([30.0, 40.0, 0.0], [150.0, 100.0, 0.0], [-10.0, 5.0, 0.0]):
        uv, _ = cam.project_world(np.array([point]), C, r)
        xy = g.spot_on_board(uv[0], detection, cam.K, cam.dist)
        assert np.allclose(xy, point[:2], atol=0.02)  # mm; the pose from 88 corners at 0.03 px


def test_spot_against_the_board_model_is_unbiased_where_the_white_level_is_not(misaligned):
    """Across a black/white edge the board's white hides the spot's dark half (px-level bias);
    against board_background's model the centroid is good to a few hundredths of a pixel."""
    scenario, renderer = misaligned
    lab = Lab(scenario)
    level(lab)
    cam = scenario.camera("z").pinhole
    errors_white, errors_model = [], []
    rng = np.random.default_rng(4)
    for aux in (-4.0, 0.0, 4.0):
        C, r = lab.camera_pose("z", 0.0, aux)
        spot_w = lab.laser_spot_w(0.0, aux)
        image = renderer.render("z", C, r, rng, laser_spot_w=spot_w)
        truth = cam.project_world(spot_w[None], C, r)[0][0]
        detection = detect_board(image, scenario.board.spec)
        spot, _ = g.locate_spot_on_board(image, detection, scenario.board.spec, cam.K, cam.dist)
        assert spot.reference == "background"
        errors_model.append(np.linalg.norm(spot.uv - truth))
        errors_white.append(np.linalg.norm(g.find_laser_spot(image).uv - truth))
    assert max(errors_model) < 0.05
    assert max(errors_white) > 0.5  # measured 1.8 px at aux 0 (the spot straddles an edge)


# --- 2. trace fit and guidance -------------------------------------------------------------------

def test_fit_trace_angle_folding_residuals_and_refusals():
    rng = np.random.default_rng(5)
    v = np.linspace(-50, 50, 7)
    for a_deg, expect, sigma in ((3.0, 3.0, 0.01), (-12.0, -12.0, 0.01), (100.0, -80.0, 0.01),
                                 (-90.0, 90.0, 0.0), (90.0, 90.0, 0.0), (-89.0, -89.0, 0.01)):
        a = math.radians(a_deg)
        pts = np.outer(v, [math.sin(a), math.cos(a)]) + [40.0, 60.0]
        noise = rng.normal(0, sigma, len(v))
        pts += np.outer(noise, [math.cos(a), -math.sin(a)])
        tr = g.fit_trace(pts[::-1])  # order does not matter
        assert tr.angle_deg == pytest.approx(expect, abs=0.02) and -90 < tr.angle_deg <= 90
        assert tr.rms_mm <= np.sqrt(np.mean(noise ** 2)) + 1e-9  # the line fits at least as well as the truth
        assert tr.rms_mm >= 0.5 * sigma
        assert tr.n_points == 7 and tr.span_mm == pytest.approx(100.0, rel=1e-6)
        assert tr.angle_sigma_deg < 0.02
    with pytest.raises(ValueError, match="at least 3"):
        g.fit_trace([[0, 0], [0, 10]])
    with pytest.raises(ValueError, match="spans"):
        g.fit_trace([[0, 0], [0.1, 1.0], [0.0, 2.0], [0.1, 3.0]])
    with pytest.raises(ValueError, match="finite"):
        g.fit_trace([[0, 0], [0, np.nan], [0, 20]])


def test_trace_guidance_sign_matches_turn_board_on_exact_spots():
    """Turning the board by turn_about_z_deg about its Z axis aligns the trace (exact lab spots)."""
    lab = Lab(load_scenario("paper-misaligned"))
    level(lab)
    aux = np.linspace(-4, 4, 5)
    trace = g.fit_trace([lab.laser_spot_w(0, a) for a in aux], aux)
    assert trace.angle_deg == pytest.approx(yaw_deg(lab), abs=1e-6)  # m = 0: the trace is at psi exactly
    assert trace.rms_mm < 1e-9 and abs(trace.curvature_per_mm) < 1e-12
    assert trace.board_distance_mm == pytest.approx(-lab.r_wt_w[2], abs=0.01)  # H from the spot's travel
    guidance = g.laser_guidance(trace, 0.01)
    assert not guidance.within_tolerance and "clockwise seen from above" in guidance.instructions[0]
    lab.turn_board([0.0, 0.0, guidance.turn_about_z_deg], about="board")
    assert abs(yaw_deg(lab)) < 1e-6
    again = g.fit_trace([lab.laser_spot_w(0, a) for a in aux], aux)
    assert g.laser_guidance(again, 0.01).within_tolerance


def test_laser_lean_and_board_yaw_cannot_be_told_apart_to_first_order():
    """What the trace can and cannot tell, on the lab's exact spots.

    A laser leaning by m (turn_laser about Y_b) tilts the trace by atan(m ȳ / H), ȳ the spot's
    offset from above the aux axis; a board turned by the same angle with m = 0 gives the same
    line. Only the curvature (m / H) differs, and with the aux axis's place on the board the
    two separate.
    """
    scenario = load_scenario("paper-misaligned")
    aux = np.linspace(-4, 4, 9)
    leaning = Lab(scenario)
    level(leaning)
    leaning.turn_laser([0.0, 3.0, 0.0])
    d = leaning.laser_direction_b
    m = d[0] / d[2]
    psi = yaw_deg(leaning)
    trace = g.fit_trace([leaning.laser_spot_w(0, a) for a in aux], aux)
    H = -leaning.r_wt_w[2]
    y_t = leaning.C_t_w @ np.array([0.0, 1.0, 0.0])  # Y_t on the board
    y_bar = float((np.asarray(trace.centroid_w) - leaning.r_wt_w[:2]) @ y_t[:2])
    assert y_bar == pytest.approx(30.0, abs=0.5)  # the laser's offset from the aux axis
    share = math.degrees(math.atan(m * y_bar / H))
    assert share == pytest.approx(0.132, abs=0.005)
    assert trace.angle_deg - psi == pytest.approx(share, abs=0.003)
    # The same line from a board turned by the laser's share and a straight laser.
    straight = Lab(scenario)
    level(straight)
    straight.turn_board([0.0, 0.0, share], about="board")
    twin = g.fit_trace([straight.laser_spot_w(0, a) for a in aux], aux)
    assert twin.angle_deg == pytest.approx(trace.angle_deg, abs=0.003)
    # Second order: the leaning laser's trace bends by m / H, the straight one's does not.
    assert trace.curvature_per_mm == pytest.approx(m / H, rel=0.02)
    assert abs(twin.curvature_per_mm) < 1e-12
    # With the aux axis's place (the truth's r_wt^w) the guidance separates the two.
    guidance = g.laser_guidance(trace, 0.01, aux_axis_w=leaning.r_wt_w[:2])
    assert guidance.laser_m == pytest.approx(m, rel=0.02) and guidance.laser_m_significant
    assert guidance.laser_tilt_deg == pytest.approx(3.0, abs=0.06)
    assert guidance.yaw_deg == pytest.approx(psi, abs=0.003)
    assert "turn it by" in guidance.instruction and "zeroes it" in guidance.instruction
    fixed = Lab(scenario)
    level(fixed)
    fixed.turn_laser([0.0, 3.0, 0.0])
    fixed.turn_laser([0.0, -guidance.laser_tilt_deg, 0.0])  # as the instruction says
    assert abs(fixed.laser_direction_b[0]) < 0.002
    twin_guidance = g.laser_guidance(twin, 0.01, aux_axis_w=straight.r_wt_w[:2])
    assert abs(twin_guidance.laser_m) < 1e-6 and not twin_guidance.laser_m_significant
    assert twin_guidance.yaw_deg == pytest.approx(yaw_deg(straight), abs=1e-6)
    # n (a lean about X_b) moves the spot off the axis: the share follows the true offset.
    crossed = Lab(scenario)
    level(crossed)
    crossed.turn_laser([-2.0, 3.0, 0.0])
    tr = g.fit_trace([crossed.laser_spot_w(0, a) for a in aux], aux)
    gd = g.laser_guidance(tr, 0.01, aux_axis_w=crossed.r_wt_w[:2])
    d = crossed.laser_direction_b
    origin_height = scenario.turntable.mount_height_mm + scenario.laser.origin_b_mm[2]
    assert gd.spot_offset_mm == pytest.approx(30.0 + (H - origin_height) * d[1] / d[2], abs=0.5)
    assert gd.yaw_deg == pytest.approx(yaw_deg(crossed), abs=0.005)
    # Trace alone (no aux axis): the combined angle only, no yaw claimed.
    alone = g.laser_guidance(tr, 0.01)
    assert alone.yaw_deg is None and alone.laser_m is not None


def test_laser_trace_end_to_end_through_the_cameras(misaligned):
    """paper-misaligned: level, sweep aux -4..+4° in 5 steps, camera Z with the spot rendered,
    detect, find, map, fit; the angle agrees with the lab's spots and the turn aligns the yaw."""
    scenario, renderer = misaligned
    lab = Lab(scenario)
    level(lab)
    rng = np.random.default_rng(11)
    aux = np.linspace(-4, 4, 5)
    measured, truth, centres, _ = sweep(lab, renderer, aux, rng)
    assert np.abs(measured - truth).max() < 0.03  # mm on the board (0.42 mm a pixel)
    trace = g.fit_trace(measured, aux, point_sigma_mm=0.006)
    true_trace = g.fit_trace(truth, aux)
    assert abs(trace.angle_deg - true_trace.angle_deg) < 0.02  # measured: 0.001°
    assert abs(true_trace.angle_deg - yaw_deg(lab)) < 1e-6
    assert trace.board_distance_mm == pytest.approx(-lab.r_wt_w[2], abs=0.5)
    axis = g.aux_axis_on_board(centres, aux, trace)
    guidance = g.laser_guidance(trace, 0.02, aux_axis_w=axis)
    assert guidance.spot_offset_mm == pytest.approx(30.0, abs=1.0)  # the laser is 30 mm off the aux axis
    assert not guidance.laser_m_significant and abs(guidance.laser_tilt_deg) < 0.5
    lab.turn_board([0.0, 0.0, guidance.turn_about_z_deg], about="board")
    assert abs(yaw_deg(lab)) < 0.05  # measured: 0.001°
    assert z_tilt_arcsec(lab) < 5.0  # the turn about Z_w keeps the board level
    again, _, _, _ = sweep(lab, renderer, aux, rng)
    assert g.laser_guidance(g.fit_trace(again, aux), 0.02).within_tolerance


def test_a_leaning_laser_measured_through_the_cameras(misaligned):
    """The laser turned by 3° about Y_b: the rendered sweep's curvature gives m, and with the aux
    axis from the camera's own poses the board's yaw comes out free of the laser's share."""
    scenario, renderer = misaligned
    lab = Lab(scenario)
    level(lab)
    lab.turn_laser([0.0, 3.0, 0.0])
    d = lab.laser_direction_b
    m = d[0] / d[2]
    aux = np.linspace(-4, 4, 5)
    measured, truth, centres, _ = sweep(lab, renderer, aux, np.random.default_rng(12))
    trace = g.fit_trace(measured, aux, point_sigma_mm=0.006)
    assert abs(trace.angle_deg - g.fit_trace(truth, aux).angle_deg) < 0.02
    guidance = g.laser_guidance(trace, 0.02, aux_axis_w=g.aux_axis_on_board(centres, aux, trace))
    assert guidance.laser_m_significant
    assert abs(guidance.laser_m - m) < 0.008  # measured over 8 seeds: 0.0025 RMS (0.14°), 0.0055 at most
    assert abs(guidance.laser_m - m) < 4 * guidance.laser_m_sigma
    assert abs(guidance.trace_angle_deg - yaw_deg(lab)) > 0.1  # the laser's share, about 0.13°
    assert abs(guidance.yaw_deg - yaw_deg(lab)) < 0.02  # measured: 0.002° RMS
    lab.turn_board([0.0, 0.0, guidance.turn_for_yaw_deg], about="board")
    assert abs(yaw_deg(lab)) < 0.02


# --- 3. coverage ----------------------------------------------------------------------------------

def fake_detection(scenario, camera_id: str, C_k_w, r_wk_w, frame_id: str = "f") -> Detection:
    cam = scenario.camera(camera_id).pinhole
    obj = scenario.board.spec.object_points()
    uv, _ = cam.project_world(obj, C_k_w, r_wk_w)
    return Detection(frame_id, uv, obj, np.arange(len(obj)), None, 0.6)


def square_on(scenario, distance_mm: float, shift_px=(0.0, 0.0)):
    """A camera pose seeing the board square-on, its centre at the image centre (+ shift)."""
    from solver.frames import rvec_tvec_to_pose as pose
    cam = scenario.camera("z")
    centre = scenario.board.outline_w().mean(axis=0)
    t = np.array([(cam.width / 2 - cam.cx + shift_px[0]) * distance_mm / cam.fx,
                  (cam.height / 2 - cam.cy + shift_px[1]) * distance_mm / cam.fy, distance_mm]) - centre
    return pose(np.zeros(3), t)


def test_frame_parameters_follow_ros():
    scenario = load_scenario("paper")
    size = (1280, 1024)
    det = fake_detection(scenario, "z", *square_on(scenario, 500.0))
    p = g.frame_parameters(det, size)
    assert p.skew < 0.01  # square-on
    img = det.image_points
    cols, rows = scenario.board.inner_corners
    corners = img[[0, cols - 1, len(img) - 1, len(img) - cols]]
    w = np.linalg.norm(corners[1] - corners[0])
    h = np.linalg.norm(corners[3] - corners[0])
    assert p.size == pytest.approx(math.sqrt(w * h / (1280 * 1024)), rel=0.01)
    border = math.sqrt(w * h)
    assert p.x == pytest.approx((img[:, 0].mean() - border / 2) / (1280 - border), abs=1e-3)
    assert p.x == pytest.approx(0.5, abs=0.01) and p.y == pytest.approx(0.5, abs=0.01)
    nearer = g.frame_parameters(fake_detection(scenario, "z", *square_on(scenario, 300.0)), size)
    assert nearer.size > p.size
    left = g.frame_parameters(fake_detection(scenario, "z", *square_on(scenario, 500.0, (-300.0, 0.0))), size)
    assert left.x < 0.2 and left.y == pytest.approx(0.5, abs=0.01)
    C, r = free_board_poses(scenario, "z", 1, np.random.default_rng(0))[0]
    tilted = g.frame_parameters(fake_detection(scenario, "z", C, r), size)
    assert 0.0 < tilted.skew <= 1.0 and all(0.0 <= v <= 1.0 for v in tilted.as_array())
    with pytest.raises(ValueError):
        g.frame_parameters(Detection("bad", None, None, None, "board not found"), size)


def test_novelty_stillness_and_coverage_progress():
    scenario = load_scenario("paper")
    size = (1280, 1024)
    a = g.FrameParams(0.5, 0.5, 0.3, 0.1)
    assert g.is_novel(a, [])
    assert not g.is_novel(g.FrameParams(0.55, 0.55, 0.3, 0.15), [a])  # L1 0.15
    assert g.is_novel(g.FrameParams(0.6, 0.6, 0.3, 0.15), [a])  # L1 0.25
    corners = np.random.default_rng(0).uniform(0, 1000, (88, 2))
    assert g.is_still(corners, corners + 0.3)
    assert not g.is_still(corners, corners + 0.4)  # 0.57 px on average
    assert not g.is_still(None, corners) and not g.is_still(corners[:10], corners)

    cov = g.Coverage(size)
    assert not cov.good_enough and cov.progress == {"x": 0, "y": 0, "size": 0, "skew": 0}
    poses = free_board_poses(scenario, "z", 60, np.random.default_rng(1))
    previous_progress = 0.0
    accepted = 0
    for n, (C, r) in enumerate(poses):
        det = fake_detection(scenario, "z", C, r, f"free-{n}")
        ok, why = cov.offer(det, prev_corners=det.image_points + 0.1)  # held still
        if ok:
            accepted += 1
            total = sum(cov.progress.values())
            assert total >= previous_progress - 1e-12  # progress never goes back
            previous_progress = total
        else:
            assert "similar" in why
        again, why = cov.offer(det, prev_corners=det.image_points + 0.1)
        assert not again  # the same view twice is never new
    assert accepted == len(cov.samples) > 10
    lo, hi = zip(*cov.ranges)
    assert lo[2] == 0.0 and lo[3] == 0.0  # size and skew are not rewarded for being small
    for name, (l, h), target in zip(g.PARAM_NAMES, cov.ranges, g.ROS_TARGET_SPANS):
        assert cov.progress[name] == pytest.approx(min(1.0, (h - l) / target))
    assert cov.good_enough == (accepted >= 40 or all(v >= 1.0 for v in cov.progress.values()))
    # A moving board is refused.
    moving = fake_detection(scenario, "z", *square_on(scenario, 350.0, (200.0, -150.0)))
    ok, why = cov.offer(moving, prev_corners=moving.image_points + 3.0)
    assert not ok and "moving" in why
    # The map: 8 x 8 cells, counts of frames; cells at the image's middle are covered.
    assert cov.occupancy.shape == (8, 8) and cov.occupancy.max() <= accepted
    assert cov.coverage_map[3:5, 3:5].all() and 0 < cov.covered_fraction <= 1
    one = g.Coverage(size)
    one.add(g.FrameParams(0, 0, 0, 0), np.array([[0.0, 0.0], [1279.0, 1023.0], [640.0, 512.0]]))
    assert one.coverage_map.sum() == 3 and one.coverage_map[0, 0] and one.coverage_map[7, 7] and one.coverage_map[4, 4]


# --- 4. verification --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def paper_corners():
    manifest, observations = simulated_corners(load_scenario("paper"), 3)
    truth = dict(manifest.truth)
    frames = truth.pop("frames")
    return ResultDocument.model_validate(truth), frames, observations


def test_reprojection_of_held_back_frames_with_the_truth(paper_corners):
    result, frames, observations = paper_corners
    true_readings = {fid: (f["turntable_deg"]["main"], f["turntable_deg"]["aux"])
                     for fid, f in frames.items() if "turntable_deg" in f}
    errors = g.reprojection_errors(result, observations, true_readings)
    assert set(errors) == set(true_readings) and len(errors) == 33
    values = np.array(list(errors.values()))
    assert np.all(np.abs(values - 0.1) < 0.03)  # the corners' 0.1 px noise, per coordinate
    # With the recorded readings the turntable's 8″ reading error adds a little.
    recorded = {o.frame_id: o.reading_deg for o in observations if o.kind == "turntable"}
    rec = np.array(list(g.reprojection_errors(result, observations, recorded).values()))
    assert 0.1 < rec.mean() < 0.15 and rec.max() < 0.3
    # The caliper gauge gives the same h (derived from body_origin_world_z_mm, or carried as derived_mount_height_mm).
    bz = result.body_origin_in_world_mm[2]
    for gauge in (Gauge(body_origin_world_z_mm=bz),
                  Gauge(body_origin_world_z_mm=bz, derived_mount_height_mm=result.gauge.mount_height_mm)):
        other = g.reprojection_errors(result.model_copy(update={"gauge": gauge}), observations, true_readings)
        assert other == pytest.approx(errors, abs=1e-6)


def test_reprojection_shows_a_wrong_result_and_refuses_unknown_frames(paper_corners):
    result, frames, observations = paper_corners
    readings = {o.frame_id: o.reading_deg for o in observations if o.kind == "turntable"}
    wrong_h = result.model_copy(update={"gauge": Gauge(mount_height_mm=result.gauge.mount_height_mm + 1.0)})
    assert np.mean(list(g.reprojection_errors(wrong_h, observations, readings).values())) > 0.5
    shifted = {k: (v[0], v[1] + 0.05) for k, v in readings.items()}
    assert np.mean(list(g.reprojection_errors(result, observations, shifted).values())) > 0.5
    with pytest.raises(ValueError, match="no observation"):
        g.reprojection_errors(result, observations, {"nope": (0.0, 0.0)})
