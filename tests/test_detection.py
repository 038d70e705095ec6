"""Board detection: physical board frame (colour rule), rejections, ChArUco, parallel detection, real images.

Synthetic images are drawn here, independently of the simulators: a high-resolution board texture
per DATASET.md's layout (square diagonal to corner (0, 0) has ``origin_square``), warped by a known
homography H (board mm -> camera px, from a pose K[r1 r2 t]) into a 4x supersampled camera image
and box-filtered down, so the true position of every corner (i, j) is H·(i·s, j·s, 1).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from solver.dataset import CharucoSpec, CheckerboardSpec
from solver.detection import (Detection, _colour_of_first_square, _orient_grid, charuco_board,
                              checkerboard_orientable, detect_board, detect_many, refine_corners_xfit, to_gray8)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OPENCV_LEFT = sorted((DATA / "opencv-left").glob("left*.jpg"))

COLS, ROWS, S = 11, 8, 20.0                      # 12 x 9 squares, DATASET.md's example
K_VGA = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
K_SXGA = np.array([[1600.0, 0, 639.5], [0, 1600.0, 511.5], [0, 0, 1]])


# --- synthetic images -----------------------------------------------------------------

def board_texture(cols: int, rows: int, s: float, origin: str, ppmm: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """Board image (white margin of one square) and B: board mm -> texture px (pixel centres at integers)."""
    sp = int(round(s * ppmm))
    tex = np.full(((rows + 3) * sp, (cols + 3) * sp), 255, np.uint8)
    for a in range(cols + 1):                 # square a spans X in [(a-1)s, a·s]
        for b in range(rows + 1):
            if ((a + b) % 2 == 0) == (origin == "black"):
                tex[(b + 1) * sp:(b + 2) * sp, (a + 1) * sp:(a + 2) * sp] = 0
    B = np.array([[ppmm, 0, 2 * sp - 0.5], [0, ppmm, 2 * sp - 0.5], [0, 0, 1.0]])
    return tex, B


def board_pose(roll: float, tilt_x: float = 0.0, tilt_y: float = 0.0, z: float = 500.0,
               shift: tuple[float, float] = (0.0, 0.0), cols: int = COLS, rows: int = ROWS,
               s: float = S) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-camera R, t: board centred on the optic axis at distance z, camera on the board's -Z side."""
    R = (cv2.Rodrigues(np.array([0, 0, np.radians(roll)]))[0] @ cv2.Rodrigues(np.array([np.radians(tilt_x), 0, 0]))[0]
         @ cv2.Rodrigues(np.array([0, np.radians(tilt_y), 0]))[0])
    centre = np.array([(cols - 1) * s / 2, (rows - 1) * s / 2, 0.0])
    return R, -R @ centre + np.array([shift[0], shift[1], z])


def warp_texture(tex: np.ndarray, B: np.ndarray, H: np.ndarray, size: tuple[int, int], ss: int = 4,
                 background: int = 128) -> np.ndarray:
    S4 = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]])
    big = cv2.warpPerspective(tex, S4 @ H @ np.linalg.inv(B), (size[0] * ss, size[1] * ss), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    return cv2.resize(big, size, interpolation=cv2.INTER_AREA)


def render(R: np.ndarray, t: np.ndarray, K: np.ndarray = K_VGA, size: tuple[int, int] = (640, 480),
           origin: str = "black", blur: float = 0.7, noise: float = 1.0, seed: int = 0,
           cols: int = COLS, rows: int = ROWS, s: float = S) -> tuple[np.ndarray, np.ndarray]:
    """Camera image of the board and its homography H (board mm -> px)."""
    tex, B = board_texture(cols, rows, s, origin)
    H = K @ np.column_stack([R[:, 0], R[:, 1], t])
    img = warp_texture(tex, B, H, size).astype(np.float64)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise:
        img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), H


def apply_h(H: np.ndarray, obj: np.ndarray) -> np.ndarray:
    p = np.column_stack([obj[:, 0], obj[:, 1], np.ones(len(obj))]) @ H.T
    return p[:, :2] / p[:, 2:]


def spec(origin: str = "black") -> CheckerboardSpec:
    return CheckerboardSpec(inner_corners=(COLS, ROWS), square_mm=S, origin_square=origin)


# --- orientation: the critical part ----------------------------------------------------

POSES = [  # roll about the optic axis (deg), tilts (deg): upright, tilted, 90°-ish, upside down
    (0, 0, 0), (35, 25, -15), (90, -20, 30), (100, 30, 10), (180, 0, 0), (180, -30, 20),
    (215, 15, 35), (270, 25, -25), (300, -35, -10),
]


@pytest.mark.parametrize("method", ["classic", "sb"])
@pytest.mark.parametrize("origin", ["black", "white"])
def test_detection_is_in_the_physical_board_frame(origin, method):
    board = spec(origin)
    obj = board.object_points()
    for n, (roll, tx, ty) in enumerate(POSES):
        image, H = render(*board_pose(roll, tx, ty), origin=origin, seed=n)
        d = detect_board(image, board, f"p{n}", method=method)
        assert d.ok, (roll, tx, ty, d.reason)
        np.testing.assert_array_equal(d.ids, np.arange(COLS * ROWS))
        np.testing.assert_allclose(d.object_points, obj)
        err = np.linalg.norm(d.image_points - apply_h(H, obj), axis=1)
        assert err.max() < 0.5, (roll, tx, ty, err.max())
        # and the one mistake that must never happen: the 180°-turned labelling
        turned = np.linalg.norm(d.image_points[::-1] - apply_h(H, obj), axis=1)
        assert turned.min() > 5.0


def test_the_raw_detectors_disagree_so_the_colour_rule_matters():
    """DATASET.md: classic starts at the black-diagonal end, SB (mostly) at the other: a 180° turn."""
    image, H = render(*board_pose(20, 10, -10))
    truth = apply_h(H, spec().object_points())
    ok, classic = cv2.findChessboardCorners(image, (COLS, ROWS))
    ok2, sb = cv2.findChessboardCornersSB(image, (COLS, ROWS), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    assert ok and ok2
    classic, sb = classic.reshape(-1, 2), sb.reshape(-1, 2)
    assert np.abs(classic - truth).max() < 1.0
    assert np.abs(sb[::-1] - truth).max() < 1.0


def test_every_order_of_the_grid_is_put_right():
    """OpenCV may return the grid in any of its 4 symmetric orders; the handedness and colour rules undo each."""
    for origin in ("black", "white"):
        image, H = render(*board_pose(40, 20, 10), origin=origin)
        truth = apply_h(H, spec().object_points()).reshape(ROWS, COLS, 2)
        gray = image.astype(np.float32)
        for order in (truth, truth[::-1, ::-1], truth[:, ::-1], truth[::-1, :]):
            fixed, why = _orient_grid(gray, order.copy(), origin)
            assert fixed is not None, why
            np.testing.assert_allclose(fixed, truth)


def test_low_contrast_colour_test_refuses_to_guess():
    image, H = render(*board_pose(10))
    flat = (128 + (image.astype(np.float64) - 128) * 0.02).astype(np.float32)   # squares 5 grey levels apart
    grid = apply_h(H, spec().object_points()).reshape(ROWS, COLS, 2)
    colour, why = _colour_of_first_square(flat, grid)
    assert colour is None and "ambiguous" in why
    colour, _ = _colour_of_first_square(image.astype(np.float32), grid)
    assert colour == "black"


@pytest.mark.parametrize("corners", [(9, 9), (10, 8), (7, 5), (4, 4)])
def test_symmetric_boards_are_refused(corners):
    board = CheckerboardSpec(inner_corners=corners, square_mm=20.0)
    assert not checkerboard_orientable(board)
    with pytest.raises(ValueError, match="180°"):
        detect_board(np.zeros((48, 64), np.uint8), board)
    with pytest.raises(ValueError, match="even x odd"):
        detect_many([("a", np.zeros((48, 64), np.uint8))], board)


def test_orientable_boards():
    for corners in ((11, 8), (9, 6), (8, 5), (2, 3)):
        assert checkerboard_orientable(CheckerboardSpec(inner_corners=corners, square_mm=1.0))


def test_unknown_method_refused():
    with pytest.raises(ValueError, match="method"):
        detect_board(np.zeros((48, 64), np.uint8), spec(), method="magic")


# --- rejections -----------------------------------------------------------------------

@pytest.mark.parametrize("method", ["classic", "sb"])
def test_blank_and_noise_images_are_rejected(method):
    blank = np.full((480, 640), 200, np.uint8)
    noise = np.random.default_rng(3).integers(0, 256, (480, 640)).astype(np.uint8)
    for image in (blank, noise):
        d = detect_board(image, spec(), "x", method=method)
        assert not d.ok and d.reason == "board not found or partial"
        assert d.image_points is None and d.object_points is None and d.ids is None


@pytest.mark.parametrize("method", ["classic", "sb"])
def test_half_board_out_of_the_image_is_rejected(method):
    image, _ = render(*board_pose(0, 0, 0, z=500, shift=(120, 0)))      # right half beyond the edge
    d = detect_board(image, spec(), "x", method=method)
    assert not d.ok and ("not found" in d.reason or "edge" in d.reason)


def test_corners_too_close_to_the_edge_are_rejected():
    image, _ = render(*board_pose(0))
    assert detect_board(image, spec()).ok
    d = detect_board(image, spec(), edge_margin_px=200)
    assert not d.ok and d.reason.startswith("corners too close to the image edge")


@pytest.mark.parametrize("method", ["classic", "sb"])
def test_heavy_blur_is_rejected_with_a_blur_reason(method):
    sharp, _ = render(*board_pose(20, 25, -15, z=600), K=K_SXGA, size=(1280, 1024), blur=0.0, noise=0.0)
    d = detect_board(sharp, spec(), method=method)
    assert d.ok and d.sharpness > 0.3
    blurred = cv2.GaussianBlur(sharp, (0, 0), 6)
    d = detect_board(blurred, spec(), method=method)
    assert not d.ok and d.reason.startswith("blurred: sharpness"), d.reason
    assert d.sharpness < 0.1


def test_sharpness_agrees_with_opencv_estimate():
    """Edge width (1/sharpness) tracks OpenCV's estimateChessboardSharpness from sharp to σ = 4 px."""
    sharp, _ = render(*board_pose(20, 25, -15), blur=0.0, noise=0.0)
    for sigma in (0.0, 1.0, 2.0, 4.0):
        image = cv2.GaussianBlur(sharp, (0, 0), sigma) if sigma else sharp
        d = detect_board(image, spec(), min_sharpness=0.0)
        assert d.ok
        ref = cv2.estimateChessboardSharpness(image, (COLS, ROWS), d.image_points.astype(np.float32))[0][0]
        assert d.edge_width_px == pytest.approx(ref, rel=0.25), sigma


def test_sixteen_bit_and_colour_images():
    image, H = render(*board_pose(30, 10, 10))
    truth = apply_h(H, spec().object_points())
    for variant in ((image.astype(np.uint16) * 16), cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)):
        d = detect_board(variant, spec())
        assert d.ok and np.abs(d.image_points - truth).max() < 0.5
    assert to_gray8(np.full((4, 4), 7, np.uint16)).dtype == np.uint8


# --- ChArUco --------------------------------------------------------------------------

CHARUCO = CharucoSpec(type="charuco", squares=(8, 6), square_mm=25.0, marker_mm=18.0, dictionary="DICT_5X5_100")


def test_charuco_object_points_agree_with_the_spec():
    for squares in ((8, 6), (5, 7), (6, 6)):
        s = CharucoSpec(type="charuco", squares=squares, square_mm=20.0, marker_mm=15.0)
        np.testing.assert_allclose(charuco_board(s).getChessboardCorners(), s.object_points())


def _charuco_image(R, t, K=K_VGA, size=(640, 480)):
    cols, rows = CHARUCO.squares
    ppmm = 8
    tex = charuco_board(CHARUCO).generateImage((int(cols * CHARUCO.square_mm * ppmm),
                                                int(rows * CHARUCO.square_mm * ppmm)), marginSize=0, borderBits=1)
    pad = int(CHARUCO.square_mm * ppmm)
    tex = cv2.copyMakeBorder(tex, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    B = np.array([[ppmm, 0, pad - 0.5], [0, ppmm, pad - 0.5], [0, 0, 1.0]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t])
    img = cv2.GaussianBlur(warp_texture(tex, B, H, size).astype(np.float64), (0, 0), 0.7)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), H


def test_charuco_ids_and_object_points():
    cols, rows = CHARUCO.squares
    for roll, tx, ty in ((0, 0, 0), (150, 25, -20), (260, -20, 25)):
        R, t = board_pose(roll, tx, ty, z=420, cols=cols + 1, rows=rows + 1, s=CHARUCO.square_mm)
        image, H = _charuco_image(R, t)
        d = detect_board(image, CHARUCO, "c")
        assert d.ok, d.reason
        assert len(d.ids) == (cols - 1) * (rows - 1)
        np.testing.assert_allclose(d.object_points, CHARUCO.object_points()[d.ids])
        err = np.linalg.norm(d.image_points - apply_h(H, d.object_points), axis=1)
        assert err.max() < 0.5, (roll, err.max())
        assert d.sharpness > 0.2


def test_charuco_partial_view_and_too_few_corners():
    cols, rows = CHARUCO.squares
    R, t = board_pose(0, 0, 0, z=420, cols=cols + 1, rows=rows + 1, s=CHARUCO.square_mm)
    image, H = _charuco_image(R, t)
    part = image.copy()
    part[:, 330:] = 255                                   # right part of the board hidden
    d = detect_board(part, CHARUCO)
    assert d.ok and 6 <= len(d.ids) < (cols - 1) * (rows - 1)
    err = np.linalg.norm(d.image_points - apply_h(H, CHARUCO.object_points()[d.ids]), axis=1)
    assert err.max() < 0.5
    tiny = image.copy()
    tiny[:, 230:] = 255
    d = detect_board(tiny, CHARUCO)
    assert not d.ok and ("partial board" in d.reason or "not found" in d.reason or "collinear" in d.reason)
    d = detect_board(np.full((480, 640), 255, np.uint8), CHARUCO)
    assert not d.ok and d.reason == "board not found"


# --- many frames ----------------------------------------------------------------------

def test_detect_many_runs_in_parallel_and_reports_progress():
    frames = [render(*board_pose(15 * k, 10, -10), seed=k)[0] for k in range(3)]
    threads: set[str] = set()
    lock = threading.Lock()

    def loader(k: int):
        def load():
            with lock:
                threads.add(threading.current_thread().name)
            time.sleep(0.05)
            return frames[k % 3] if k != 5 else np.zeros((480, 640), np.uint8)
        return load

    calls: list[tuple[int, int]] = []
    ids = [f"f{k}" for k in range(8)]
    out = detect_many([(f"f{k}", loader(k)) for k in range(8)], spec(), workers=4,
                      progress=lambda d, n: calls.append((d, n)))
    assert list(out) == ids
    assert all(isinstance(d, Detection) and d.frame_id == fid for fid, d in out.items())
    assert not out["f5"].ok and all(out[f].ok for f in ids if f != "f5")
    assert len(threads) > 1 and all(name.startswith("detect") for name in threads)
    assert calls[0] == (0, 8) and calls[-1] == (8, 8)
    assert [c[0] for c in calls] == list(range(9))
    # mappings of plain arrays work too, and equal the serial result
    many = detect_many({"a": frames[0], "b": frames[1]}, spec(), method="sb")
    np.testing.assert_allclose(many["a"].image_points, detect_board(frames[0], spec(), method="sb").image_points)


def test_detect_many_errors():
    with pytest.raises(ValueError, match="duplicate"):
        detect_many([("a", np.zeros((8, 8), np.uint8)), ("a", np.zeros((8, 8), np.uint8))], spec())

    def broken():
        raise OSError("disk on fire")

    with pytest.raises(OSError, match="disk on fire"):
        detect_many([("a", broken)], spec())
    assert detect_many([], spec()) == {}


# --- real images ----------------------------------------------------------------------

def test_opencv_left_all_detected_and_labelled_like_classic_with_black_origin():
    """OpenCV's 13 sample images (9 x 6 inner corners, 10 x 7 squares: orientable). With origin_square
    black our labels coincide with findChessboardCorners' order on every image (the square diagonal to
    its first corner is black); with white they are the same corners turned by 180°."""
    images = [(p.stem, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in OPENCV_LEFT]
    black = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0)
    white = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0, origin_square="white")
    got_b = detect_many(images, black)
    got_w = detect_many(images, white)
    assert all(d.ok for d in got_b.values()), {k: d.reason for k, d in got_b.items() if not d.ok}
    for name, image in images:
        found, raw = cv2.findChessboardCorners(image, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        raw = raw.reshape(-1, 2)
        nearest = np.linalg.norm(got_b[name].image_points[:, None] - raw[None], axis=2).argmin(axis=1)
        np.testing.assert_array_equal(nearest, np.arange(54))      # same order as OpenCV's raw corners
        np.testing.assert_allclose(got_w[name].image_points, got_b[name].image_points[::-1])
        assert 0.25 < got_b[name].sharpness < 0.5          # edges 2.5-3.5 px wide, as OpenCV estimates


# --- corner refinement ------------------------------------------------------------------

@pytest.mark.parametrize("blur,noise", [(0.7, 1.0), (1.3, 3.0)])
def test_xfit_refinement_is_nearer_the_truth_than_cornersubpix(blur, noise):
    """One tilted view (SXGA, 4x supersampled, blurred, noisy), corners against H: the X-junction fit
    after cornerSubPix has a smaller RMS error, and every corner's fit was used."""
    R, t = board_pose(25, tilt_x=30, tilt_y=-20, z=600.0)
    img, H = render(R, t, K=K_SXGA, size=(1280, 1024), blur=blur, noise=noise, seed=3)
    truth = apply_h(H, spec().object_points())
    rms = {}
    for refine in ("subpix", "xfit"):
        d = detect_board(img, spec(), refine=refine)
        assert d.ok, d.reason
        rms[refine] = float(np.sqrt(np.mean((d.image_points - truth) ** 2)))
    print(f"blur {blur}, noise {noise}: RMS per coordinate {rms}")
    assert rms["xfit"] < 0.8 * rms["subpix"], rms
    _, used = refine_corners_xfit(img, detect_board(img, spec()).image_points, (ROWS, COLS), 11)
    assert used.all()


def test_xfit_refinement_refuses_a_corner_where_there_is_none():
    """A start point in a flat square (no X-junction) keeps its start and is flagged, never moved."""
    R, t = board_pose(0, z=600.0)
    img, H = render(R, t, K=K_SXGA, size=(1280, 1024), seed=4)
    corners = apply_h(H, spec().object_points())
    flat = corners.copy()
    square = apply_h(H, np.array([[0.5 * S, 0.5 * S, 0.0]]))[0]   # the middle of a square
    flat[COLS + 1] = square
    refined, used = refine_corners_xfit(img, flat, (ROWS, COLS), 8)
    assert not used[COLS + 1] and np.array_equal(refined[COLS + 1], square)
    assert used.sum() == len(corners) - 1


def test_unknown_refinement_refused():
    with pytest.raises(ValueError, match="refinement"):
        detect_board(np.zeros((100, 100), np.uint8), spec(), refine="magic")


def test_the_sharpness_of_a_board_with_hundreds_of_edges_is_measured():
    """cv2.remap refuses maps of 32767 columns or more and the edge-width test samples 138 points an
    edge: a 15 x 11 board's 304 edges once crashed it. Here 400 edges of one vertical step edge
    blurred by a known Gaussian: the measured 10-90 % width is the blur's (2.563 σ)."""
    from solver.detection import _edge_width_px

    sigma = 1.5
    x = np.arange(400, dtype=np.float64)
    step = np.where(x < 200, 30.0, 220.0)             # black left of column 200, white right
    kernel = np.exp(-0.5 * (np.arange(-8, 9) / sigma) ** 2)
    row = np.convolve(np.pad(step, 8, mode="edge"), kernel / kernel.sum(), mode="valid")
    gray = np.tile(row, (400, 1)).astype(np.float32)
    n = 400                                            # edges along x = 199.5, from y to y + 60, black on the left
    ys = np.linspace(20, 320, n)
    a = np.stack([np.full(n, 199.5), ys], axis=1)
    b = np.stack([np.full(n, 199.5), ys + 60.0], axis=1)
    width = _edge_width_px(gray, a, b, np.ones(n, bool))  # n = (-d_y, d_x) = (-60, 0): towards the black side
    assert width == pytest.approx(2.563 * sigma, rel=0.1)
