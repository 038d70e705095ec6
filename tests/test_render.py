"""The renderer against the truth: detected corners, pixel-area means, colour rule, beacons.

Every check is a measurement against the scenario's truth projection (cv2.projectPoints
with the camera's K and dist) or against a brute-force integral; pixels in OpenCV's
convention, lengths in mm, board frame as DATASET.md.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from simulators.render import (
    BEACON_SIGMA_PX, Renderer, board_colour, board_image, corners_on_board,
)
from simulators.scene import OpticsSettings, Scenario, load_scenario
from solver.detection import detect_board
from solver.frames import Mat3, Rx, Rz, Vec3
from solver.planning import plan_camera

SCENARIOS = [("paper", 0), ("paper-misaligned", 0), ("random", 1), ("random", 2)]
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
SUBPIX_WIN = (5, 5)


# --- helpers ---------------------------------------------------------------------------------

def with_render(scenario: Scenario, **settings) -> Scenario:
    """A copy of ``scenario`` with some RenderSettings changed."""
    return scenario.model_copy(update={"render": scenario.render.model_copy(update=settings)})


def inner_corners_w(scenario: Scenario) -> np.ndarray:
    """Inner corners (N, 3) mm in the board frame, row by row (OpenCV's object-point order)."""
    cols, rows = scenario.board.inner_corners
    s = scenario.board.square_mm
    j, i = np.mgrid[0:rows, 0:cols]
    return np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=1)


def truth_pixels(scenario: Scenario, camera_id: str, C_k_w: Mat3, r_wk_w: Vec3) -> np.ndarray:
    """cv2.projectPoints of the inner corners with the camera's K and dist, (N, 2) px."""
    cam = scenario.camera(camera_id).pinhole
    R = C_k_w.T
    uv, _ = cv2.projectPoints(inner_corners_w(scenario), cv2.Rodrigues(R)[0], -R @ r_wk_w, cam.K, cam.dist)
    return uv.reshape(-1, 2)


def match_order(detected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Detection minus truth (N, 2) px, for the detection's order or its reverse, whichever is nearer."""
    errors = [detected - truth, detected[::-1] - truth]
    return min(errors, key=lambda e: float(np.sum(e ** 2)))


def subpix_error(image: np.ndarray, scenario: Scenario, truth: np.ndarray) -> np.ndarray:
    """findChessboardCorners + cornerSubPix on ``image``, minus the truth, (N, 2) px."""
    found, corners = cv2.findChessboardCorners(
        image, scenario.board.inner_corners, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert found, "board not found"
    corners = cv2.cornerSubPix(image, corners, SUBPIX_WIN, (-1, -1), SUBPIX_CRITERIA)
    return match_order(corners.reshape(-1, 2), truth)


def free_pose(scenario: Scenario, camera_id: str, rng: np.random.Generator,
              distance_mm: tuple[float, float] = (300.0, 600.0), tilt_deg: float = 35.0,
              margin_px: float = 20.0) -> tuple[Mat3, Vec3]:
    """A free board pose (C_k^w, r_wk^w): the board 300..600 mm in front of the camera, tilted up
    to 35° about a random axis in its plane, spun about the optic axis, all squares in view."""
    cam = scenario.camera(camera_id).pinhole
    cols, rows = scenario.board.inner_corners
    s = scenario.board.square_mm
    centre = np.array([(cols - 1) * s / 2, (rows - 1) * s / 2, 0.0])
    for _ in range(1000):
        axis_deg = rng.uniform(0.0, 180.0)
        tilt = Rz(axis_deg) @ Rx(rng.uniform(-tilt_deg, tilt_deg)) @ Rz(-axis_deg)
        C_k_w = tilt @ Rz(rng.uniform(-180.0, 180.0))  # camera z along +Z_w, from the -Z_w side, when untilted
        aim = centre + np.r_[rng.uniform(-20.0, 20.0, 2), 0.0]
        r_wk_w = aim - rng.uniform(*distance_mm) * C_k_w[:, 2]
        uv, in_front = cam.project_world(scenario.board.outline_w(), C_k_w, r_wk_w)
        if in_front.all() and cam.inside(uv, margin_px).all():
            return C_k_w, r_wk_w
    raise AssertionError("no free pose found")


def accuracy_poses(scenario: Scenario) -> list[tuple[str, Mat3, Vec3]]:
    """Per camera the first planned reading (an end of the main-axis sweep) and the last (an end
    of the aux sweep), plus two free poses: (camera id, C_k^w, r_wk^w)."""
    geometry = scenario.geometry()
    poses = []
    for camera_id in scenario.camera_ids:
        readings = plan_camera(geometry, camera_id, 11).readings_deg
        for main, aux in (readings[0], readings[-1]):
            poses.append((camera_id, *scenario.camera_pose(camera_id, main, aux)))
    rng = np.random.default_rng(7)
    for camera_id in scenario.camera_ids[:2]:
        poses.append((camera_id, *free_pose(scenario, camera_id, rng)))
    return poses



@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="module")
def paper_renderer(paper: Scenario) -> Renderer:
    return Renderer(paper)


def zero_pose(scenario: Scenario) -> tuple[Mat3, Vec3]:
    """Camera z at the zero pose, where it faces the board."""
    return scenario.camera_pose("z", 0.0, 0.0)


# --- corner accuracy -------------------------------------------------------------------------

@pytest.mark.parametrize("name,seed", SCENARIOS)
def test_detected_corners_match_truth(name: str, seed: int):
    scenario = load_scenario(name, seed)
    renderer = Renderer(scenario)
    errors = []
    for n, (camera_id, C_k_w, r_wk_w) in enumerate(accuracy_poses(scenario)):
        image = renderer.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(100 + n))
        assert image.dtype == np.uint8 and image.shape == (1024, 1280)
        e = subpix_error(image, scenario, truth_pixels(scenario, camera_id, C_k_w, r_wk_w))
        assert np.abs(e).max() < 0.2, f"{camera_id} frame {n}: worst corner {np.abs(e).max():.3f} px"
        errors.append(e)
    rms = np.sqrt(np.mean(np.concatenate(errors) ** 2, axis=0))
    assert (rms < 0.05).all(), f"{name}-{seed}: RMS per coordinate {rms} px"


def test_pixel_means_are_exact_area_integrals():
    """Pixel values against brute force: 80 x 80 point samples per pixel mapped onto the board,
    on a random scenario (distortion), a tilted view and a fractional white margin."""
    base = load_scenario("random", 1)
    scenario = base.model_copy(update={"board": base.board.model_copy(update={"border_squares": 0.5})})
    renderer = Renderer(scenario)
    cam = scenario.camera("z").pinhole
    C_k_w, r_wk_w = scenario.camera_pose("z", 26.0, 2.0)
    X, Y, valid = corners_on_board(*renderer.rays("z"), C_k_w, r_wk_w)
    image = board_image(renderer.grid, X, Y, valid, scenario.render.background_dn)
    # pixels on edges: where the image differs from its neighbour
    rows, cols = np.nonzero(np.abs(np.diff(image, axis=1)) > 1.0)
    pick = np.random.default_rng(0).choice(rows.size, 150, replace=False)
    n = 80
    offsets = (np.arange(n) + 0.5) / n - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
    errors = []
    for v, u in zip(rows[pick], cols[pick]):
        pts = np.stack([u + du, v + dv], axis=1).reshape(-1, 1, 2)
        ray = cam.normalized_rays(pts.reshape(-1, 2))
        d = np.c_[ray, np.ones(len(ray))] @ C_k_w.T
        p = r_wk_w + (-r_wk_w[2] / d[:, 2])[:, None] * d
        errors.append(image[v, u] - board_colour(scenario.board, scenario.render, p[:, 0], p[:, 1]).mean())
    errors = np.array(errors)
    # point sampling on an 80 x 80 grid is itself good to about contrast / 80 / 4 at worst
    assert np.sqrt(np.mean(errors ** 2)) < 0.1
    assert np.abs(errors).max() < 0.6


# --- the colour rule, the visible side -------------------------------------------------------

def sample(image: np.ndarray, scenario: Scenario, camera_id: str, C_k_w: Mat3, r_wk_w: Vec3,
           point_w: tuple[float, float, float]) -> float:
    """Image value at the nearest pixel to a world point's projection."""
    uv, _ = scenario.camera(camera_id).pinhole.project_world(np.array([point_w]), C_k_w, r_wk_w)
    u, v = np.rint(uv[0]).astype(int)
    return float(image[v, u])


@pytest.mark.parametrize("origin", ["black", "white"])
def test_origin_square_colour(paper: Scenario, origin: str):
    scenario = paper.model_copy(update={"board": paper.board.model_copy(update={"origin_square": origin})})
    st = scenario.render
    mid = (st.black_dn + st.white_dn) / 2
    s = scenario.board.square_mm
    C_k_w, r_wk_w = zero_pose(scenario)
    image = Renderer(scenario).render("z", C_k_w, r_wk_w, np.random.default_rng(0))
    origin_cell = sample(image, scenario, "z", C_k_w, r_wk_w, (-s / 2, -s / 2, 0.0))
    neighbour = sample(image, scenario, "z", C_k_w, r_wk_w, (s / 2, -s / 2, 0.0))
    margin = sample(image, scenario, "z", C_k_w, r_wk_w, (-1.5 * s, -1.5 * s, 0.0))
    assert (origin_cell < mid) == (origin == "black")
    assert (neighbour < mid) == (origin == "white")
    assert abs(margin - st.white_dn) < 5


def test_board_seen_from_behind_shows_background(paper: Scenario):
    scenario = with_render(paper, read_noise_dn=0.0)
    renderer = Renderer(scenario)
    C_k_w, r_wk_w = zero_pose(scenario)
    front = renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(0))
    assert (front < 40).sum() > 10_000 and (front > 200).sum() > 10_000  # the board, from the front
    # mirror the camera through the board plane (a rotation by 180° about X_w through the board centre)
    flip = np.diag([1.0, -1.0, -1.0])
    centre = np.array([75.0, 52.5, 0.0])
    C_back, r_back = flip @ C_k_w, centre + flip @ (r_wk_w - centre)
    assert r_back[2] > 0
    back = renderer.render("z", C_back, r_back, np.random.default_rng(0), laser_spot_w=np.array([75.0, 52.5, 0.0]))
    assert (back == scenario.render.background_dn).all()


def test_camera_looking_away_shows_background(paper: Scenario):
    scenario = with_render(paper, read_noise_dn=0.0)
    C_k_w, r_wk_w = zero_pose(scenario)
    away = C_k_w @ Rx(180.0)  # optic axis towards -Z_w: the plane lies behind the camera
    image = Renderer(scenario).render("z", away, r_wk_w, np.random.default_rng(0))
    assert (image == scenario.render.background_dn).all()


# --- beacons, laser, exposure, bit depth -----------------------------------------------------

def points_at_pixels(scenario: Scenario, camera_id: str, C_k_w: Mat3, r_wk_w: Vec3, uv: np.ndarray,
                     depth_mm: float) -> np.ndarray:
    """World points (N, 3) mm that camera ``camera_id`` sees at pixels ``uv`` (N, 2), ``depth_mm`` away."""
    rays = scenario.camera(camera_id).pinhole.normalized_rays(uv)
    return r_wk_w + (depth_mm * np.c_[rays, np.ones(len(rays))]) @ C_k_w.T


def centroid(diff: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """Intensity-weighted centroid (u, v) px of ``diff`` in a (2 half + 1)² window about ``uv``."""
    u0, v0 = np.rint(uv).astype(int)
    win = diff[v0 - half:v0 + half + 1, u0 - half:u0 + half + 1].astype(float)
    vv, uu = np.mgrid[v0 - half:v0 + half + 1, u0 - half:u0 + half + 1]
    return np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()


def test_beacon_centroids_at_projection(paper: Scenario, paper_renderer: Renderer):
    C_k_w, r_wk_w = zero_pose(paper)
    targets = np.array([[100.3, 80.7], [1180.62, 60.15], [60.49, 950.5], [1215.77, 990.08]])
    beacons_w = points_at_pixels(paper, "z", C_k_w, r_wk_w, targets, 250.0)
    truth, in_front = paper.camera("z").pinhole.project_world(beacons_w, C_k_w, r_wk_w)
    assert in_front.all()
    plain = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3))
    lit = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3), beacons_w=beacons_w)
    diff = lit.astype(float) - plain.astype(float)  # same noise draws: the blobs alone, plus rounding
    assert np.abs(diff).sum() > 0
    half = int(np.ceil(4 * BEACON_SIGMA_PX))
    for uv in truth:
        u0, v0 = np.rint(uv).astype(int)
        assert lit[v0, u0] > 0.85 * 255  # near saturation
        assert np.hypot(*(centroid(diff, uv, half) - uv)) < 0.05


def test_beacon_behind_the_board_is_hidden(paper: Scenario, paper_renderer: Renderer):
    C_k_w, r_wk_w = zero_pose(paper)
    s = paper.board.square_mm
    seen_through_board = np.array([[2 * s, 2 * s, 100.0]])  # on the far side, line of sight through the board
    plain = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3))
    lit = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3), beacons_w=seen_through_board)
    assert np.array_equal(plain, lit)


def test_laser_spot_at_projection(paper: Scenario, paper_renderer: Renderer):
    C_k_w, r_wk_w = zero_pose(paper)
    s = paper.board.square_mm
    spot_w = np.array([3.5 * s, 3.5 * s, 0.0])  # the middle of a black square (i + j even)
    (uv,), _ = paper.camera("z").pinhole.project_world(spot_w[None], C_k_w, r_wk_w)
    plain = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3))
    lit = paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(3), laser_spot_w=spot_w)
    diff = lit.astype(float) - plain.astype(float)
    assert diff.max() > 150
    assert np.hypot(*(centroid(diff, uv, 9) - uv)) < 0.1


def test_exposure_scales_and_saturates(paper: Scenario):
    scenario = with_render(paper, read_noise_dn=0.0, blur_sigma_px=0.0)
    renderer = Renderer(scenario)
    C_k_w, r_wk_w = zero_pose(scenario)
    s = scenario.board.square_mm
    image = renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(0), exposure=2.0)
    st = scenario.render
    assert sample(image, scenario, "z", C_k_w, r_wk_w, (0.5 * s, -0.5 * s, 0.0)) == 255  # white: saturated
    assert sample(image, scenario, "z", C_k_w, r_wk_w, (-0.5 * s, -0.5 * s, 0.0)) == 2 * st.black_dn
    assert image[0, 0] == 2 * st.background_dn


def test_sixteen_bit_is_the_same_picture_scaled(paper: Scenario):
    C_k_w, r_wk_w = zero_pose(paper)
    eight = Renderer(with_render(paper, read_noise_dn=0.0)).render("z", C_k_w, r_wk_w, np.random.default_rng(0))
    sixteen = Renderer(with_render(paper, read_noise_dn=0.0, bit_depth=16)).render(
        "z", C_k_w, r_wk_w, np.random.default_rng(0))
    assert sixteen.dtype == np.uint16 and sixteen.shape == eight.shape
    assert np.abs(sixteen / 257.0 - eight).max() <= 0.5 + 1e-9


def test_same_seed_same_image(paper: Scenario, paper_renderer: Renderer):
    C_k_w, r_wk_w = zero_pose(paper)
    beacons_w = points_at_pixels(paper, "z", C_k_w, r_wk_w, np.array([[100.0, 100.0]]), 300.0)

    def render(seed: int) -> np.ndarray:
        return paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(seed), beacons_w=beacons_w,
                                     laser_spot_w=np.array([30.0, 30.0, 0.0]))

    first, again, other = render(5), render(5), render(6)
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    assert np.abs(first.astype(int) - other.astype(int)).max() <= 12  # only the read noise differs


# --- per-camera optics: the harsh variant ---------------------------------------------------

def with_camera_optics(scenario: Scenario, camera_id: str, **optics) -> Scenario:
    """A copy of ``scenario`` whose camera ``camera_id`` has OpticsSettings(**optics), read noise 0
    unless given (the others keep theirs)."""
    settings = OpticsSettings(**{"read_noise_dn": 0.0, **optics})
    cams = [c.model_copy(update={"optics": settings}) if c.id == camera_id else c for c in scenario.cameras]
    return scenario.model_copy(update={"cameras": cams})


def test_sharp_optics_are_the_default_render(paper: Scenario, paper_renderer: Renderer):
    C_k_w, r_wk_w = zero_pose(paper)
    assert paper.camera("z").optics == "sharp" and paper.camera("z").optics_settings.neutral
    explicit = Renderer(paper.with_optics(OpticsSettings())).render("z", C_k_w, r_wk_w, np.random.default_rng(4))
    assert np.array_equal(explicit, paper_renderer.render("z", C_k_w, r_wk_w, np.random.default_rng(4)))


def test_harsh_optics_blur_edges_and_the_detector_still_finds_the_board(paper: Scenario):
    """The detector's 10-90 % edge width (about 2.5 σ + 0.3 px under a Gaussian blur σ >= 1 px,
    solver/detection.py) measures the harsh preset's defocus σ 1.3 px; corners stay within 0.2 px."""
    harsh = paper.with_optics("harsh")
    assert harsh.camera("z").optics_settings.blur_sigma_px == 1.3
    C_k_w, r_wk_w = zero_pose(harsh)
    image = Renderer(harsh).render("z", C_k_w, r_wk_w, np.random.default_rng(1))
    d = detect_board(image, harsh.board.spec)
    assert d.ok, d.reason
    assert abs(d.edge_width_px - (2.5 * 1.3 + 0.3)) < 0.3, d.edge_width_px
    sharp = detect_board(Renderer(paper).render("z", C_k_w, r_wk_w, np.random.default_rng(1)), paper.board.spec)
    assert sharp.edge_width_px < d.edge_width_px - 1.0   # the default blur σ 0.6 px: about 2 px
    uv, _ = harsh.camera("z").pinhole.project_world(d.object_points, C_k_w, r_wk_w)
    assert np.abs(d.image_points - uv).max() < 0.2


def test_shot_and_read_noise_in_a_flat_patch(paper: Scenario):
    """Board taken down: a flat background of 90 DN; variance = level / (e-/DN) + read² + 1/12 (rounding)."""
    scenario = with_camera_optics(paper, "z", electrons_per_dn=16.0, read_noise_dn=1.5)
    C_k_w, r_wk_w = zero_pose(scenario)
    image = Renderer(scenario).render("z", C_k_w, r_wk_w, np.random.default_rng(2), board=False)
    patch = image[312:712, 440:840].astype(float)
    level = scenario.render.background_dn
    expected = np.sqrt(level / 16.0 + 1.5 ** 2 + 1.0 / 12.0)
    assert abs(patch.mean() - level) < 0.1
    assert abs(patch.std() / expected - 1.0) < 0.03, (patch.std(), expected)


def test_vignetting_darkens_the_corners_by_its_fraction(paper: Scenario):
    scenario = with_camera_optics(paper, "z", vignetting=0.35)
    cam = scenario.camera("z")
    C_k_w, r_wk_w = zero_pose(scenario)
    image = Renderer(scenario).render("z", C_k_w, r_wk_w, np.random.default_rng(0), board=False).astype(float)
    centre = image[int(round(cam.cy)), int(round(cam.cx))]
    corners = {(0, 0): image[0, 0], (0, -1): image[0, -1], (-1, 0): image[-1, 0], (-1, -1): image[-1, -1]}
    # the farthest corner from the principal point loses the whole fraction, the others a bit less
    assert abs(min(corners.values()) / centre - 0.65) < 0.01
    assert all(0.65 - 0.01 < v / centre < 0.75 for v in corners.values())


def test_uneven_light_and_low_contrast_on_the_board(paper: Scenario):
    """Against the plain render (blur and noise off): white and black pixels move to the glare's
    levels (mid ± contrast x half range); the light ramps linearly along X_w, within ±15 %."""
    plain_sc = with_camera_optics(paper, "z", blur_sigma_px=0.0)
    C_k_w, r_wk_w = zero_pose(plain_sc)
    plain = Renderer(plain_sc).render("z", C_k_w, r_wk_w, np.random.default_rng(0)).astype(float)
    st = paper.render
    mid = 0.5 * (st.black_dn + st.white_dn)
    glare = Renderer(with_camera_optics(paper, "z", blur_sigma_px=0.0, contrast=0.5)).render(
        "z", C_k_w, r_wk_w, np.random.default_rng(0)).astype(float)
    white, black = plain == st.white_dn, plain == st.black_dn
    assert white.sum() > 10_000 and black.sum() > 10_000
    assert np.abs(glare[white] - (mid + 0.5 * (st.white_dn - mid))).max() <= 0.5
    assert np.abs(glare[black] - (mid + 0.5 * (st.black_dn - mid))).max() <= 0.5
    lit = Renderer(with_camera_optics(paper, "z", blur_sigma_px=0.0, illumination_gradient=0.15,
                                      illumination_direction_deg=0.0)).render(
        "z", C_k_w, r_wk_w, np.random.default_rng(0)).astype(float)
    ratio = lit[white] / plain[white]
    assert 0.85 - 0.005 < ratio.min() < 0.95 and 1.05 < ratio.max() < 1.15 + 0.005
    # linear in the board's X_w: the pixels' board points, from the camera's rays
    v, u = np.nonzero(white)
    points = points_at_pixels(paper, "z", C_k_w, r_wk_w, np.column_stack([u, v]).astype(float), 1.0)
    along = r_wk_w[0] + (points[:, 0] - r_wk_w[0]) * (-r_wk_w[2] / (points[:, 2] - r_wk_w[2]))
    slope, offset = np.polyfit(along, ratio, 1)
    assert slope > 0 and np.abs(ratio - (slope * along + offset)).max() < 0.01
