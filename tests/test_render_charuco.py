"""ChArUco boards in the renderer: the cell table against OpenCV's own board image, pixel means
against brute-force integrals, detected ChArUco corners against the truth projection.

Board frame as DATASET.md: for ChArUco, OpenCV's (squares over [0, cols·s] x [0, rows·s], the
square at the origin black, chessboard corner id k at ((k % (cols-1) + 1)·s, (k // (cols-1) + 1)·s)).
Pixels in OpenCV's convention, lengths in mm.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from simulators.capture import free_board_poses
from simulators.render import (
    MAX_CROSSINGS, Renderer, board_colour, board_image, colour_grid, corners_on_board, occluded_by_board,
)
from simulators.scene import BoardTruth, Scenario, load_scenario
from solver.dataset import CharucoSpec
from solver.detection import charuco_board, detect_board
from solver.planning import plan_camera

CHARUCO = dict(type="charuco", squares=(12, 9), square_mm=15.0, marker_mm=11.0, dictionary="DICT_5X5_100")
TIGHT_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)


def with_board(scenario: Scenario, **board) -> Scenario:
    return scenario.model_copy(update={"board": BoardTruth(**board)})


def opencv_board(board: BoardTruth) -> "cv2.aruco.CharucoBoard":
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    return cv2.aruco.CharucoBoard(board.squares, board.square_mm, board.marker_mm, d)


# --- the board model -------------------------------------------------------------------------

def test_charuco_board_truth_spec_and_frame():
    board = BoardTruth(**CHARUCO)
    assert board.inner_corners == (11, 8)
    spec = board.spec
    assert isinstance(spec, CharucoSpec)
    assert (spec.type, spec.squares, spec.square_mm, spec.marker_mm, spec.dictionary) == (
        "charuco", (12, 9), 15.0, 11.0, "DICT_5X5_100")
    cv_corners = np.asarray(opencv_board(board).getChessboardCorners(), dtype=float)
    k = np.arange(11 * 8)
    formula = np.stack([(k % 11 + 1) * 15.0, (k // 11 + 1) * 15.0, np.zeros(k.size)], axis=1)
    np.testing.assert_array_equal(cv_corners, formula)
    np.testing.assert_array_equal(spec.object_points(), formula)
    np.testing.assert_array_equal(board.outline_w(), [[0, 0, 0], [180, 0, 0], [180, 135, 0], [0, 135, 0]])
    # the checkerboard is as it was
    checker = BoardTruth()
    assert checker.type == "checkerboard" and checker.squares is None and checker.spec.type == "checkerboard"
    np.testing.assert_array_equal(checker.outline_w(), [[-15, -15, 0], [165, -15, 0], [165, 120, 0], [-15, 120, 0]])
    # a scenario with a ChArUco board survives the JSON round trip of the capture workers
    scenario = with_board(load_scenario("paper"), **CHARUCO)
    assert Scenario.model_validate_json(scenario.model_dump_json()).board == board
    assert BoardTruth(type="charuco", squares=(5, 7), square_mm=20.0, marker_mm=15.0).dictionary == "DICT_5X5_100"


@pytest.mark.parametrize("change,match", [
    ({"marker_mm": 15.0}, "marker_mm"),
    ({"marker_mm": 16.0}, "marker_mm"),
    ({"dictionary": "DICT_FOO"}, "unknown ArUco dictionary"),
    ({"dictionary": "CALIB_CB_FAST_CHECK"}, "unknown ArUco dictionary"),
    ({"dictionary": "DICT_4X4_50"}, "need 54 markers; DICT_4X4_50 has 50"),
    ({"squares": None}, "needs squares"),
    ({"marker_mm": None}, "needs squares"),
    ({"squares": (2, 9)}, "at least 3 x 3"),
    ({"inner_corners": (11, 9)}, "disagree with squares"),
    ({"origin_square": "white"}, "origin_square"),
    ({"square_mm": 0.0}, "square_mm"),
])
def test_charuco_board_truth_rejects(change: dict, match: str):
    with pytest.raises(ValidationError, match=match):
        BoardTruth(**{**CHARUCO, **change})


def test_checkerboard_rejects_charuco_fields():
    with pytest.raises(ValidationError, match="ChArUco fields"):
        BoardTruth(marker_mm=11.0)


# --- the cell table against OpenCV ------------------------------------------------------------

BOARDS = [
    CHARUCO,
    dict(type="charuco", squares=(7, 5), square_mm=20.0, marker_mm=14.0, dictionary="DICT_4X4_50"),
    dict(type="charuco", squares=(6, 8), square_mm=10.0, marker_mm=7.5, dictionary="DICT_6X6_250"),
    dict(type="charuco", squares=(5, 5), square_mm=30.0, marker_mm=22.0, dictionary="DICT_APRILTAG_36h11"),
]


@pytest.mark.parametrize("spec", BOARDS, ids=lambda b: f"{b['squares'][0]}x{b['squares'][1]}-{b['dictionary']}")
def test_cell_table_matches_opencv_board_image(spec: dict):
    """Every cell of the colour grid has the colour of OpenCV's generateImage at the cell centre
    (about 20 px per bit cell; the image's x runs along +X and its y along +Y)."""
    board = BoardTruth(**spec)
    settings = load_scenario("paper").render
    grid = colour_grid(board, settings)
    cv_board = opencv_board(board)
    cols, rows = board.squares
    bits = cv_board.getDictionary().markerSize + 2
    square_px = math.ceil(20 * bits * board.square_mm / board.marker_mm)
    image = cv_board.generateImage((cols * square_px, rows * square_px), marginSize=0, borderBits=1)
    px_per_mm = square_px / board.square_mm
    # grid lines: per square its two edges, the marker's and the bit cells' (bits + 1 per marker)
    assert len(grid.xb) == cols * (bits + 2) + 1 + 2 and len(grid.yb) == rows * (bits + 2) + 1 + 2
    # every marker corner of OpenCV's board lies on grid lines
    marker_corners = np.concatenate([np.asarray(c, dtype=float).reshape(4, 3) for c in cv_board.getObjPoints()])
    assert np.abs(marker_corners[:, :1] - grid.xb[None, :]).min(axis=1).max() < 1e-5
    assert np.abs(marker_corners[:, 1:2] - grid.yb[None, :]).min(axis=1).max() < 1e-5
    cx, cy = 0.5 * (grid.xb[:-1] + grid.xb[1:]), 0.5 * (grid.yb[:-1] + grid.yb[1:])
    inside_x = (cx > 0) & (cx < cols * board.square_mm)
    inside_y = (cy > 0) & (cy < rows * board.square_mm)
    # grid cell (i, j) of the table is [xb[i-1], xb[i]) x [yb[j-1], yb[j])
    table = grid.colour[1:-1, 1:-1][np.ix_(inside_y, inside_x)]
    X, Y = np.meshgrid(cx[inside_x], cy[inside_y])
    opencv = image[np.floor(Y * px_per_mm).astype(int), np.floor(X * px_per_mm).astype(int)]
    assert set(np.unique(opencv)) == {0, 255}
    white = table == settings.white_dn
    assert np.all(white | (table == settings.black_dn))
    assert np.array_equal(white, opencv == 255), f"{np.sum(white != (opencv == 255))} of {white.size} cells differ"
    # the margin is white, beyond it the background
    margin = np.ones(grid.colour.shape, bool)
    margin[1:-1, 1:-1][np.ix_(inside_y, inside_x)] = False
    margin[[0, -1], :] = margin[:, [0, -1]] = False
    assert np.all(grid.colour[margin] == settings.white_dn)
    assert np.all(grid.colour[[0, -1], :] == settings.background_dn)
    assert np.all(grid.colour[:, [0, -1]] == settings.background_dn)


def test_checkerboard_grid_unchanged():
    grid = colour_grid(BoardTruth(), load_scenario("paper").render)
    np.testing.assert_array_equal(grid.xb, 15.0 * np.arange(-2, 13))
    np.testing.assert_array_equal(grid.yb, 15.0 * np.arange(-2, 10))


def test_occlusion_uses_the_charuco_extent():
    """Beacons behind the board: the ChArUco squares and margin span [-15, 195] x [-15, 150] mm."""
    board = BoardTruth(**CHARUCO)
    camera = np.array([90.0, 67.5, -500.0])
    f = 500.0 / 600.0  # the board plane's share of the way from the camera to a point at Z = +100

    def behind(hit_x: float, hit_y: float) -> list[float]:
        return [90.0 + (hit_x - 90.0) / f, 67.5 + (hit_y - 67.5) / f, 100.0]

    points = np.array([behind(90, 67.5), behind(190, 67.5), behind(-20, 67.5), behind(90, 148), behind(90, 155)])
    assert occluded_by_board(board, points, camera).tolist() == [True, True, False, True, False]


# --- exact pixel-area means -------------------------------------------------------------------

def test_charuco_pixel_means_are_exact_area_integrals():
    """Pixel values against brute force (80 x 80 point samples per pixel mapped onto the board) on
    marker and square edges: distorted camera, a free pose, fractional white margin."""
    scenario = with_board(load_scenario("random", 1), **{**CHARUCO, "border_squares": 0.5})
    renderer = Renderer(scenario)
    cam = scenario.camera("z").pinhole
    (C_k_w, r_wk_w), = free_board_poses(scenario, "z", 1, np.random.default_rng(3))
    X, Y, valid = corners_on_board(*renderer.rays("z"), C_k_w, r_wk_w)
    image = board_image(renderer.grid, X, Y, valid, scenario.render.background_dn)
    rows, cols = np.nonzero(np.abs(np.diff(image, axis=1)) > 1.0)
    pick = np.random.default_rng(0).choice(rows.size, 200, replace=False)
    n = 80
    offsets = (np.arange(n) + 0.5) / n - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
    errors = []
    for v, u in zip(rows[pick], cols[pick]):
        ray = cam.normalized_rays(np.stack([u + du, v + dv], axis=1))
        d = np.c_[ray, np.ones(len(ray))] @ C_k_w.T
        p = r_wk_w + (-r_wk_w[2] / d[:, 2])[:, None] * d
        errors.append(image[v, u] - board_colour(scenario.board, scenario.render, p[:, 0], p[:, 1]).mean())
    errors = np.array(errors)
    assert np.sqrt(np.mean(errors ** 2)) < 0.1
    assert np.abs(errors).max() < 0.6


# --- detected corners against the truth -------------------------------------------------------

def view_poses(scenario: Scenario) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Per camera the first and the last planned reading, and two free poses (300..600 mm, tilt up to 35°)."""
    geometry = scenario.geometry()
    poses = []
    for camera_id in scenario.camera_ids:
        readings = plan_camera(geometry, camera_id, 11).readings_deg
        for main, aux in (readings[0], readings[-1]):
            poses.append((camera_id, *scenario.camera_pose(camera_id, main, aux)))
    rng = np.random.default_rng(5)
    for camera_id in scenario.camera_ids:
        poses.extend((camera_id, C, r) for C, r in free_board_poses(scenario, camera_id, 2, rng))
    return poses


@pytest.fixture(scope="module")
def charuco_views():
    """(camera id, C_k^w, r_wk^w, image, detection, truth px of the detected ids) per view."""
    scenario = with_board(load_scenario("paper"), **CHARUCO)
    renderer = Renderer(scenario)
    spec = scenario.board.spec
    views = []
    for n, (camera_id, C_k_w, r_wk_w) in enumerate(view_poses(scenario)):
        X, Y, valid = corners_on_board(*renderer.rays(camera_id), C_k_w, r_wk_w)
        ci, cj = renderer.grid.cell(X, Y)
        worst = max(np.abs(np.diff(a, axis=ax))[valid[1:, :] & valid[:-1, :] if ax == 0 else valid[:, 1:] & valid[:, :-1]].max()
                    for a in (ci, cj) for ax in (0, 1))
        assert worst <= MAX_CROSSINGS, f"view {n}: a pixel edge crosses {worst} grid lines: fallback, not exact"
        image = renderer.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(100 + n))
        detection = detect_board(image, spec, f"view-{n}")
        assert detection.ok, f"view {n} ({camera_id}): {detection.reason}"
        cam = scenario.camera(camera_id).pinhole
        R = C_k_w.T
        truth, _ = cv2.projectPoints(detection.object_points, cv2.Rodrigues(R)[0], -R @ r_wk_w, cam.K, cam.dist)
        views.append((camera_id, C_k_w, r_wk_w, image, detection, truth.reshape(-1, 2)))
    return scenario, views


def test_detected_charuco_corners_match_truth(charuco_views):
    """detect_board's ChArUco corners minus the truth projection of the same ids' object points.

    Measured: 0.044 / 0.045 px RMS per coordinate (x / y) over these 12 views (0.047 / 0.049 on the
    6 planned ones, 0.040 / 0.040 on the free ones), worst corner 0.20 px. The figure is OpenCV's
    ChArUco refinement, not the rendering: it runs cornerSubPix with a window as large as the
    distance to the nearest marker corner allows (up to 10 px) and stops at 0.1 px steps, so
    marker edges enter the window; see the next test for the rendering's own figure."""
    scenario, views = charuco_views
    total = len(scenario.board.spec.object_points())
    errors = []
    for n, (camera_id, _, _, _, detection, truth) in enumerate(views):
        assert len(detection.ids) == total, f"view {n}: {len(detection.ids)} of {total} corners"
        np.testing.assert_array_equal(detection.object_points, scenario.board.spec.object_points()[detection.ids])
        e = detection.image_points - truth
        assert np.sqrt(np.mean(e ** 2)) < 0.08, f"view {n} ({camera_id}): RMS {np.sqrt(np.mean(e ** 2)):.3f} px"
        assert np.abs(e).max() < 0.35, f"view {n} ({camera_id}): worst corner {np.abs(e).max():.3f} px"
        errors.append(e)
    rms = np.sqrt(np.mean(np.concatenate(errors) ** 2, axis=0))
    assert (rms < 0.05).all(), f"RMS per coordinate {rms} px"


def test_charuco_corners_render_like_checkerboard_corners(charuco_views):
    """The rendering's own figure: cornerSubPix (eps 1e-4 px, half window 3, which stays off the
    markers) on the ChArUco image is < 0.05 px RMS per coordinate against the truth (measured
    0.041 / 0.041, the same as on the checkerboard with this window), and it lands
    where the same refinement lands on a checkerboard rendered at the same relative pose (the
    checkerboard frame is the ChArUco frame shifted by one square; same squares, same noise):
    the ChArUco render is the checkerboard render, exact, around every corner."""
    scenario, views = charuco_views
    checker = load_scenario("paper")
    renderer = Renderer(checker)
    shift = np.array([checker.board.square_mm, checker.board.square_mm, 0.0])
    errors = []
    for n, (camera_id, C_k_w, r_wk_w, image, detection, truth) in enumerate(views):
        start = detection.image_points.astype(np.float32).reshape(-1, 1, 2)
        refined = cv2.cornerSubPix(image, start.copy(), (3, 3), (-1, -1), TIGHT_SUBPIX).reshape(-1, 2)
        board_image_ = renderer.render(camera_id, C_k_w, r_wk_w - shift, np.random.default_rng(100 + n))
        on_checker = cv2.cornerSubPix(board_image_, start.copy(), (3, 3), (-1, -1), TIGHT_SUBPIX).reshape(-1, 2)
        assert np.abs(refined - on_checker).max() < 0.002, f"view {n} ({camera_id})"
        errors.append(refined - truth)
    rms = np.sqrt(np.mean(np.concatenate(errors) ** 2, axis=0))
    assert (rms < 0.05).all(), f"RMS per coordinate {rms} px"
