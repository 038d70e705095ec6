"""Calibration-board detection: image in, corners in the PHYSICAL board frame out (DATASET.md).

A checkerboard detection is only useful once every corner carries its physical label. OpenCV's
two chessboard detectors label the same board differently (``findChessboardCorners`` starts at the
black-diagonal end of an even x odd board, ``findChessboardCornersSB`` usually, not always, at the
other end), so this module never trusts their order. ``_orient_grid`` puts the corners into the board
frame of DATASET.md:

* inner corner (i, j), i < columns, j < rows, lies at (i·s, j·s, 0) mm;
* the square diagonal to corner (0, 0), at X < 0 and Y < 0, has the colour ``board.origin_square``;
* Z = X × Y points away from the camera (CONVENTIONS.md: a camera that sees the board sits on its
  -Z side), so in the image the X direction turned by +90° (x right, y down) is the Y direction.

Of the four orders a columns x rows grid can come in (as found, turned by 180°, reversed along i,
reversed along j), the handedness rule keeps two (as found, 180°) and the colour rule picks one of
those, provided columns + rows is odd: a 180° turn then swaps the colours of the squares around the
first corner. Boards with columns + rows even (odd x odd or even x even squares, every square board)
look the same after a 180° turn and are refused with ``ValueError``.

The colour test reads the squares *inside* the corner grid: by the checkerboard parity the square
between corners (0, 0), (1, 0), (0, 1), (1, 1) has the same colour as the outer square diagonal to
(0, 0), so the whole interior votes (each pair of neighbouring squares compared locally, which keeps
the test sound under uneven light); a low-contrast or inconsistent vote rejects the frame instead of
guessing.

ChArUco boards (``CharucoSpec``) carry their own ids; the board frame is OpenCV's for that board
(``CharucoBoard.getChessboardCorners()``, which equals ``CharucoSpec.object_points()``).

Every frame is judged before use and rejected with a reason, never guessed: no board, a partial or
inconsistent grid, corners too close to the image edge, or blur. Sharpness is ``1 / edge width`` in
1/px, where the edge width is the 10 %-90 % rise of the black-to-white edges between neighbouring
corners, measured on the black side (OpenCV's ``estimateChessboardSharpness`` measures the same
width; 1.3-1.7 px on a sharp render, 2.5-3.5 px on OpenCV's sample images, about 2.5·σ + 0.3 px
under a Gaussian blur σ ≥ 1 px). Pixels follow OpenCV: the centre of the top-left pixel is (0, 0).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from solver.dataset import CharucoSpec, CheckerboardSpec

Board = CheckerboardSpec | CharucoSpec

METHODS = ("classic", "sb", "quick")
DEFAULT_METHOD = "classic"
DEFAULT_MIN_SHARPNESS = 0.15        # 1/px: edges wider than ~6.7 px (Gaussian σ ≳ 2 px) are "blurred"
DEFAULT_EDGE_MARGIN_PX = 5.0        # corners nearer the image border than this are rejected
MIN_CHARUCO_CORNERS = 6
MIN_COLOUR_CONTRAST = 10.0          # grey levels (8-bit) between neighbouring squares for the colour test
MIN_COLOUR_AGREEMENT = 0.9          # fraction of neighbouring-square pairs that must agree

_CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
_SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
HALF_SCALE_MIN_SIDE = 960              # px: the classic search runs at half scale on images this large
DEFAULT_SUBPIX_EPS = 1e-4           # px; OpenCV's left_intrinsics.yml was made with 0.1 (and a half window of 11)


@dataclass(frozen=True)
class Detection:
    """One frame's board detection, in the physical board frame; ``reason`` says why it was rejected."""

    frame_id: str
    image_points: np.ndarray | None     # (N, 2) float64 px, OpenCV pixel convention
    object_points: np.ndarray | None    # (N, 3) float64 mm, physical board frame (DATASET.md)
    ids: np.ndarray | None              # (N,) int: j·columns + i (checkerboard) or ChArUco corner id
    reason: str | None                  # None when usable, else why the frame was rejected
    sharpness: float | None = None      # 1 / edge width, 1/px (higher is sharper)

    @property
    def ok(self) -> bool:
        return self.reason is None and self.image_points is not None

    @property
    def edge_width_px(self) -> float | None:
        return None if not self.sharpness else 1.0 / self.sharpness


def _rejected(frame_id: str, reason: str, sharpness: float | None = None) -> Detection:
    return Detection(frame_id, None, None, None, reason, sharpness)


# --- board checks ---------------------------------------------------------------------

def checkerboard_orientable(board: CheckerboardSpec) -> bool:
    """True when the colour rule can orient the board: columns + rows (inner corners) odd."""
    return (board.columns + board.rows) % 2 == 1


def require_orientable(board: CheckerboardSpec) -> None:
    """Raise ValueError, with the reason and the fix, for a board no rotation test can orient."""
    if checkerboard_orientable(board):
        return
    cols, rows = board.columns, board.rows
    raise ValueError(
        f"checkerboard with {cols} x {rows} inner corners ({cols + 1} x {rows + 1} squares) maps onto "
        "itself under a 180° turn (the squares' colours repeat), so its detections cannot be put into "
        "the physical board frame; use an even x odd count of squares, e.g. 12 x 9 squares = "
        "11 x 8 inner corners (DATASET.md)")


# --- image preparation ----------------------------------------------------------------

def to_gray8(image: np.ndarray) -> np.ndarray:
    """An 8-bit grey view of a grey or BGR image; 16-bit and float images are scaled to their 99.9th percentile."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"want a 2-D grey image (or BGR), got shape {np.shape(image)}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    f = img.astype(np.float64)
    if not np.isfinite(f).all():
        f = np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0)
    lo = float(f.min())
    hi = float(np.percentile(f, 99.9))
    if hi <= lo:
        hi = lo + 1.0
    return np.clip(np.round((f - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


_REMAP_MAX_COLUMNS = 32_000
"""cv2.remap refuses maps of 32767 columns or more, so points go in rows of at most this many."""


def _remap_points(gray_f: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at the points (x[i], y[i]) (flat arrays), float32."""
    n = x.size
    cols = max(1, min(n, _REMAP_MAX_COLUMNS))
    rows = -(-n // cols)
    mapx = np.zeros(rows * cols, np.float32)
    mapy = np.zeros(rows * cols, np.float32)
    mapx[:n], mapy[:n] = x, y
    out = cv2.remap(gray_f, mapx.reshape(rows, cols), mapy.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


def _sample(gray_f: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at points (..., 2), OpenCV pixel convention."""
    flat = pts.reshape(-1, 2)
    return _remap_points(gray_f, flat[:, 0], flat[:, 1]).reshape(pts.shape[:-1]).astype(np.float64)


def _sample_xy(gray_f: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``_sample`` at points given by their x and y arrays (same shape), float64."""
    return _remap_points(gray_f, x.reshape(-1), y.reshape(-1)).reshape(x.shape).astype(np.float64)


def _edge_distance(points: np.ndarray, width: int, height: int) -> float:
    x, y = points[:, 0], points[:, 1]
    return float(min(x.min(), y.min(), (width - 1) - x.max(), (height - 1) - y.max()))


# --- sharpness ------------------------------------------------------------------------

def _edge_width_px(gray_f: np.ndarray, a: np.ndarray, b: np.ndarray, black_on_left: np.ndarray) -> float | None:
    """Median 10-90 % width (px) of the edges between corner pairs a -> b (E, 2).

    ``black_on_left[e]`` says whether the black square lies on the side of (-d_y, d_x), d = b - a.
    The profile runs from the edge's midpoint perpendicular into the black square; for a symmetric
    blur the midpoint sits at 50 % and the 10 % level at half the full width from it.
    """
    if len(a) == 0:
        return None
    d = b - a
    length = np.linalg.norm(d, axis=1)
    keep = length > 4.0
    if not keep.any():
        return None
    a, d, length, black_on_left = a[keep], d[keep], length[keep], black_on_left[keep]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
    n[~black_on_left] *= -1.0
    mid = a + 0.5 * d
    steps = np.linspace(0.0, 0.45, 46)                       # fraction of the edge length
    # Sample points mid + steps·length·n + along·d, averaged over a short stretch along the edge
    # (along) to beat noise: laid out (along, step, edge) per coordinate, so NumPy's loops run over
    # the edges (a layout of (edge, step, along, xy) cost 3x the time), with the same operations
    # in the same order per point, so the same bits.
    reach = steps[:, None] * length[None, :]                 # (46, E)
    along = np.array([-0.15, 0.0, 0.15])
    xy = [(mid[:, c] + reach * n[:, c])[None, :, :] + (along[:, None] * d[:, c])[:, None, :] for c in (0, 1)]
    s = _sample_xy(gray_f, xy[0], xy[1])                     # (3, 46, E)
    prof = ((s[0] + s[1] + s[2]) / 3.0).T                    # (E, 46): edge -> black centre, the mean over along
    edge = prof[:, 0]
    black = prof[:, -6:].mean(axis=1)
    rise = edge - black
    ok = rise > 4.0
    if not ok.any():
        return None
    prof, edge, black, rise, length = prof[ok], edge[ok], black[ok], rise[ok], length[ok]
    level = black + 0.2 * rise                               # 10 % of the full black-to-white rise
    below = prof <= level[:, None]
    first = np.argmax(below, axis=1)                         # first sample at or below the level
    first = np.where(below.any(axis=1), first, prof.shape[1] - 1)
    first = np.maximum(first, 1)
    rows = np.arange(len(prof))
    p0, p1 = prof[rows, first - 1], prof[rows, first]
    frac = np.clip((p0 - level) / np.maximum(p0 - p1, 1e-9), 0.0, 1.0)
    t = (steps[first - 1] + frac * (steps[first] - steps[first - 1])) * length
    return float(np.median(2.0 * t))


# --- checkerboard ---------------------------------------------------------------------

def _subpix_half_window(grid: np.ndarray) -> int:
    steps = np.concatenate([np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
                            np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel()])
    return int(np.clip(round(0.4 * np.percentile(steps, 5)), 2, 11))


def _grid_problem(grid: np.ndarray) -> str | None:
    """None if the (rows, cols, 2) grid is a consistent lattice (no jumps, one handedness), else why not."""
    di = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dj = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    for steps in (di, dj):
        med = float(np.median(steps))
        if med < 2.0 or steps.max() > 3.0 * med or steps.min() < med / 3.0:
            return "corner grid inconsistent (uneven spacing)"
    u = grid[:-1, 1:] - grid[:-1, :-1]
    v = grid[1:, :-1] - grid[:-1, :-1]
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    if not ((cross > 0).all() or (cross < 0).all()):
        return "corner grid inconsistent (folded)"
    return None


def _colour_of_first_square(gray_f: np.ndarray, grid: np.ndarray) -> tuple[str | None, str]:
    """Colour of the square between corners [0,0], [0,1], [1,0], [1,1] of the grid, by a local vote.

    Returns (colour or None, explanation). Each square's mean is taken over its central part; every
    pair of neighbouring squares votes on which parity class is darker.
    """
    p00, p10, p01, p11 = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]
    u = np.linspace(0.3, 0.7, 5)
    U, V = np.meshgrid(u, u)
    U, V = U[None, None, :, :, None], V[None, None, :, :, None]
    pts = ((1 - U) * (1 - V) * p00[:, :, None, None] + U * (1 - V) * p10[:, :, None, None]
           + (1 - U) * V * p01[:, :, None, None] + U * V * p11[:, :, None, None])
    means = _sample(gray_f, pts).mean(axis=(2, 3))           # (rows-1, cols-1)
    qj, qi = np.indices(means.shape)
    sign = np.where((qi + qj) % 2 == 0, 1.0, -1.0)           # +1: same class as the first square
    # difference (first-class minus other-class) for every pair of neighbouring squares
    diffs = np.concatenate([((means[:, :-1] - means[:, 1:]) * sign[:, :-1]).ravel(),
                            ((means[:-1, :] - means[1:, :]) * sign[:-1, :]).ravel()])
    if diffs.size == 0:
        return None, "too few squares for the colour test"
    darker = float(np.mean(diffs < 0))
    agreement = max(darker, 1.0 - darker)
    contrast = float(np.median(np.abs(diffs)))
    if contrast < MIN_COLOUR_CONTRAST or agreement < MIN_COLOUR_AGREEMENT:
        return None, (f"square colours ambiguous (contrast {contrast:.1f} grey levels, "
                      f"{100 * agreement:.0f} % of neighbouring squares agree)")
    return ("black" if darker > 0.5 else "white"), ""


def _orient_grid(gray_f: np.ndarray, grid: np.ndarray, origin_square: str) -> tuple[np.ndarray | None, str]:
    """Put a (rows, cols, 2) grid in OpenCV's order into the physical board order (module docstring)."""
    u = (grid[:, 1:] - grid[:, :-1]).reshape(-1, 2).mean(axis=0)
    v = (grid[1:, :] - grid[:-1, :]).reshape(-1, 2).mean(axis=0)
    if u[0] * v[1] - u[1] * v[0] < 0:          # mirrored order: the i-turn-by-+90° is not j
        grid = grid[::-1, :]
    colour, why = _colour_of_first_square(gray_f, grid)
    if colour is None:
        return None, why
    if colour != origin_square:
        grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid), ""


def _classic_corners(gray: np.ndarray, size: tuple[int, int], full_scale_fallback: bool = True) -> np.ndarray | None:
    """findChessboardCorners' corners (N, 1, 2) px at full resolution, or None.

    On images of HALF_SCALE_MIN_SIDE px or more the search runs on a 2x area-downscaled copy
    (a quarter of the pixels; its corners, within about a pixel, are then refined by cornerSubPix
    at full resolution like any other), and falls back to the full image when the board is not
    found there (small or distant boards). Measured on the rendered paper capture (63 frames,
    1280 x 1024): the search costs 0.22 s of CPU instead of 0.74 s and the refined corners
    differ from a full-resolution search by at most 1.2e-4 px (cornerSubPix's stopping step).
    ``full_scale_fallback=False``: no fallback (the ``quick`` method of live views).
    """
    h, w = gray.shape[:2]
    if min(h, w) >= HALF_SCALE_MIN_SIDE:
        small = cv2.resize(gray, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        found, corners = cv2.findChessboardCorners(small, size, flags=_CLASSIC_FLAGS)
        if found and corners is not None:
            return corners * 2.0 + 0.5          # pixel centres: small pixel i covers full pixels 2i, 2i + 1
        if not full_scale_fallback:
            return None
    found, corners = cv2.findChessboardCorners(gray, size, flags=_CLASSIC_FLAGS)
    return corners if found and corners is not None else None


# --- corner refinement: a blurred X-junction fitted to the pixels ----------------------

REFINEMENTS = ("subpix", "xfit")
DEFAULT_REFINE = "subpix"
XFIT_ITERATIONS = 6
XFIT_HALF_WINDOW = 11             # px: the largest cornerSubPix window (_subpix_half_window)
XFIT_MAX_SHIFT_PX = 1.0              # a fit that moves the corner further from cornerSubPix's is not used
_N_LINEAR = 6


def _xfit_model(params: np.ndarray, du: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model values (N, M) and transposed Jacobian (N, 11, M) of the blurred X-junction at pixel offsets (du, dv).

    ``params`` (N, 11): corner (cu, cv) px relative to the window's centre pixel, the two edges'
    normal angles φ1, φ2 rad, the blur s px (the edge profile is erf(d / (√2 s)) at signed distance d
    from an edge line), then the linear coefficients L0..L5 of
    I = L0 + L1 du + L2 dv + (L3 + L4 du + L5 dv) · e1 e2, e_i = erf(n_i·(p - c) / (√2 s)):
    a mean level and a contrast, each with a linear ramp across the window (uneven light, vignetting).
    """
    from scipy.special import erf

    cu, cv, p1, p2, sb = (params[:, k:k + 1] for k in range(5))
    L = params[:, 5:]
    ru, rv = du - cu, dv - cv
    n1u, n1v, n2u, n2v = np.cos(p1), np.sin(p1), np.cos(p2), np.sin(p2)
    d1, d2 = n1u * ru + n1v * rv, n2u * ru + n2v * rv
    k = 1.0 / (np.sqrt(2.0) * sb)
    e1, e2 = erf(d1 * k), erf(d2 * k)
    g1 = (2.0 / np.sqrt(np.pi)) * k * np.exp(-(d1 * k) ** 2)      # de1/dd1
    g2 = (2.0 / np.sqrt(np.pi)) * k * np.exp(-(d2 * k) ** 2)
    e = e1 * e2
    amp = L[:, 3:4] + L[:, 4:5] * du + L[:, 5:6] * dv
    model = L[:, 0:1] + L[:, 1:2] * du + L[:, 2:3] * dv + amp * e
    a1, a2 = amp * g1 * e2, amp * e1 * g2
    Jt = np.empty((model.shape[0], 11, model.shape[1]))
    Jt[:, 0] = -(a1 * n1u + a2 * n2u)
    Jt[:, 1] = -(a1 * n1v + a2 * n2v)
    Jt[:, 2] = a1 * (n1u * rv - n1v * ru)
    Jt[:, 3] = a2 * (n2u * rv - n2v * ru)
    Jt[:, 4] = -(a1 * d1 + a2 * d2) / sb
    Jt[:, 5], Jt[:, 6], Jt[:, 7] = 1.0, du, dv
    Jt[:, 8], Jt[:, 9], Jt[:, 10] = e, e * du, e * dv
    return model, Jt


def refine_corners_xfit(gray: np.ndarray, corners: np.ndarray, grid_shape: tuple[int, int],
                        half_window: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners (N, 2) px refined by fitting a blurred X-junction to the raw pixels around each.

    cornerSubPix's corners (``corners``, in grid order over ``grid_shape`` = (rows, cols)) start a
    Levenberg-Marquardt fit, per corner, of :func:`_xfit_model` to the grey levels of the pixels
    within ``half_window`` px (a disc) of the start: two straight edges crossing at the corner under
    a Gaussian blur, with a mean level and a contrast that may vary linearly across the window.
    The model is point-symmetric about its corner like the true image of a checkerboard corner
    under any perspective and any symmetric blur, and the pixels are used as they are, not
    interpolated. The start edges run to the neighbouring corners. Returns the refined corners and
    a bool (N,) mask of those whose fit was used (converged, within XFIT_MAX_SHIFT_PX of the start,
    a blur between 0.2 and ``half_window`` px); the others keep the start.
    """
    img = np.asarray(gray, dtype=np.float64)
    h = int(half_window)
    pts = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    rows, cols = grid_shape
    grid = pts.reshape(rows, cols, 2)
    di = np.gradient(grid, axis=1).reshape(-1, 2)        # along the board's i direction
    dj = np.gradient(grid, axis=0).reshape(-1, 2)
    # edge normals: the edge along i has its normal perpendicular to i
    phi = np.stack([np.arctan2(di[:, 0], -di[:, 1]), np.arctan2(dj[:, 0], -dj[:, 1])], axis=1)
    centre = np.rint(pts).astype(int)
    ou, ov = np.meshgrid(np.arange(-h, h + 1), np.arange(-h, h + 1))
    disc = (ou ** 2 + ov ** 2) <= (h + 0.5) ** 2
    ou, ov = ou[disc].astype(float), ov[disc].astype(float)
    H, W = img.shape
    uu = np.clip(centre[:, 0:1] + ou[None].astype(int), 0, W - 1)
    vv = np.clip(centre[:, 1:2] + ov[None].astype(int), 0, H - 1)
    values = img[vv, uu]                                      # (N, M)
    n = len(pts)
    du, dv = ou[None, :], ov[None, :]
    params = np.zeros((n, 11))
    params[:, 0:2] = pts - centre
    params[:, 2:4] = phi
    params[:, 4] = 1.0
    # linear coefficients at the start: least squares given the geometry
    _, Jt = _xfit_model(params, du, dv)
    Bt = Jt[:, 5:]
    params[:, 5:] = np.linalg.solve(Bt @ Bt.transpose(0, 2, 1) + 1e-9 * np.eye(_N_LINEAR),
                                    Bt @ values[..., None])[..., 0]
    lam = np.full(n, 1e-3)
    model, Jt = _xfit_model(params, du, dv)
    cost = np.sum((values - model) ** 2, axis=1)
    for _ in range(XFIT_ITERATIONS):
        A = Jt @ Jt.transpose(0, 2, 1)
        g = Jt @ (values - model)[..., None]
        D = np.einsum("nii->ni", A)[:, :, None] * np.eye(11)[None]
        step = np.linalg.solve(A + lam[:, None, None] * (D + 1e-9 * np.eye(11)), g)[..., 0]
        trial = params + step
        trial[:, 4] = np.maximum(trial[:, 4], 0.05)
        m_new, J_new = _xfit_model(trial, du, dv)
        c_new = np.sum((values - m_new) ** 2, axis=1)
        better = c_new <= cost
        params[better], model[better], Jt[better], cost[better] = trial[better], m_new[better], J_new[better], c_new[better]
        lam = np.where(better, lam / 3.0, lam * 4.0)
    refined = centre + params[:, 0:2]
    ok = (np.linalg.norm(refined - pts, axis=1) <= XFIT_MAX_SHIFT_PX) & (params[:, 4] > 0.2) \
        & (params[:, 4] < h) & np.isfinite(refined).all(axis=1)
    return np.where(ok[:, None], refined, pts), ok


def _find_checkerboard(gray: np.ndarray, board: CheckerboardSpec, method: str,
                       subpix_window: int | None, subpix_eps: float, refine: str = DEFAULT_REFINE
                       ) -> np.ndarray | None:
    size = (board.columns, board.rows)
    if method in ("classic", "quick"):
        corners = _classic_corners(gray, size, full_scale_fallback=method == "classic")
        if corners is None:
            return None
        corners = corners.reshape(-1, 1, 2).astype(np.float32)
        grid = corners.reshape(board.rows, board.columns, 2).astype(np.float64)
        half = subpix_window if subpix_window is not None else _subpix_half_window(grid)
        room = int(_edge_distance(grid.reshape(-1, 2), gray.shape[1], gray.shape[0])) - 1
        half = max(1, min(half, room)) if subpix_window is None else half
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, float(subpix_eps))
        corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
        points = corners.reshape(-1, 2).astype(np.float64)
        if refine == "xfit":
            points, _ = refine_corners_xfit(gray, points, (board.rows, board.columns),
                                            min(half, XFIT_HALF_WINDOW))
        return points
    found, corners = cv2.findChessboardCornersSB(gray, size, flags=_SB_FLAGS)
    if not found or corners is None:
        return None
    return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def _checkerboard_edges(grid: np.ndarray, origin_square: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corner pairs (a, b) of every edge of the oriented grid and whether black lies left of a -> b."""
    rows, cols = grid.shape[:2]
    even_black = origin_square == "black"      # square class of (qi + qj) even is the origin colour
    j, i = np.indices((rows, cols - 1))
    # along +X: the left side (-d_y, d_x) is +Y, i.e. the square (qi, qj) = (i, j)
    a_h, b_h = grid[:, :-1].reshape(-1, 2), grid[:, 1:].reshape(-1, 2)
    black_h = (((i + j) % 2 == 0) == even_black).ravel()
    j, i = np.indices((rows - 1, cols))
    # along +Y: the left side is -X, i.e. the square (qi, qj) = (i - 1, j)
    a_v, b_v = grid[:-1, :].reshape(-1, 2), grid[1:, :].reshape(-1, 2)
    black_v = (((i - 1 + j) % 2 == 0) == even_black).ravel()
    return np.vstack([a_h, a_v]), np.vstack([b_h, b_v]), np.concatenate([black_h, black_v])


def _detect_checkerboard(gray: np.ndarray, board: CheckerboardSpec, frame_id: str, method: str,
                         min_sharpness: float, edge_margin_px: float, subpix_window: int | None,
                         subpix_eps: float, refine: str = DEFAULT_REFINE) -> Detection:
    points = _find_checkerboard(gray, board, method, subpix_window, subpix_eps, refine)
    if points is None:
        return _rejected(frame_id, "board not found or partial")
    if not np.isfinite(points).all():
        return _rejected(frame_id, "board not found or partial (non-finite corners)")
    grid = points.reshape(board.rows, board.columns, 2)
    problem = _grid_problem(grid)
    if problem:
        return _rejected(frame_id, problem)
    margin = _edge_distance(points, gray.shape[1], gray.shape[0])
    if margin < edge_margin_px:
        return _rejected(frame_id, f"corners too close to the image edge: {margin:.1f} px < {edge_margin_px:g} px")
    # The colour and sharpness tests sample within about one square of the corner grid: convert
    # only that part of the image to float (samples and results are the same as on the whole image).
    pad = 2.0 * max(float(np.linalg.norm(np.diff(grid, axis=1), axis=2).max()),
                    float(np.linalg.norm(np.diff(grid, axis=0), axis=2).max())) + 4.0
    x0, y0 = (max(int(np.floor(v - pad)), 0) for v in points.min(axis=0))
    x1, y1 = (min(int(np.ceil(v + pad)) + 1, n) for v, n in zip(points.max(axis=0), gray.shape[::-1]))
    offset = np.array([x0, y0], dtype=np.float64)
    gray_f = gray[y0:y1, x0:x1].astype(np.float32)
    local, why = _orient_grid(gray_f, grid - offset, board.origin_square)
    if local is None:
        return _rejected(frame_id, why)
    oriented = local + offset
    width = _edge_width_px(gray_f, *_checkerboard_edges(local, board.origin_square))
    sharpness = None if width is None else 1.0 / max(width, 1e-6)
    if sharpness is None:
        return _rejected(frame_id, "blurred or low contrast: no measurable edges")
    if sharpness < min_sharpness:
        return _rejected(frame_id, f"blurred: sharpness {sharpness:.3f} < {min_sharpness:g} "
                                   f"(edges {width:.1f} px wide)", sharpness)
    n = board.columns * board.rows
    return Detection(frame_id, oriented.reshape(-1, 2).copy(), board.object_points().astype(np.float64),
                     np.arange(n), None, sharpness)


# --- ChArUco --------------------------------------------------------------------------

@lru_cache(maxsize=16)
def _charuco_board(squares: tuple[int, int], square_mm: float, marker_mm: float, dictionary: str):
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.CharucoBoard(squares, square_mm, marker_mm, d)


def charuco_board(board: CharucoSpec) -> "cv2.aruco.CharucoBoard":
    """OpenCV's board for a CharucoSpec (cached; treat as read-only)."""
    return _charuco_board(tuple(board.squares), float(board.square_mm), float(board.marker_mm), board.dictionary)


def _black_squares(cv_board, squares: tuple[int, int], square_mm: float) -> np.ndarray:
    """(rows, cols) bool: which squares of a ChArUco board are black (the ones without a marker)."""
    cols, rows = squares
    black = np.ones((rows, cols), bool)
    for marker in cv_board.getObjPoints():
        c = np.asarray(marker).reshape(-1, 3)[:, :2].mean(axis=0) / square_mm
        black[int(c[1]), int(c[0])] = False
    return black


def _detect_charuco(gray: np.ndarray, board: CharucoSpec, frame_id: str, min_sharpness: float,
                    edge_margin_px: float) -> Detection:
    cv_board = charuco_board(board)
    detector = cv2.aruco.CharucoDetector(cv_board)      # one per call: detectors are not shared across threads
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if corners is None or ids is None or len(ids) == 0:
        return _rejected(frame_id, "board not found" if n_markers == 0 else
                         f"board not found: {n_markers} markers but no ChArUco corners")
    points = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    ids = np.asarray(ids, dtype=int).ravel()
    order = np.argsort(ids)
    points, ids = points[order], ids[order]
    total = cv_board.getChessboardCorners().shape[0]
    if len(ids) < MIN_CHARUCO_CORNERS:
        return _rejected(frame_id, f"partial board: {len(ids)} of {total} corners (< {MIN_CHARUCO_CORNERS})")
    if cv_board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return _rejected(frame_id, f"corners collinear ({len(ids)} of {total})")
    keep = np.array([_edge_distance(p[None], gray.shape[1], gray.shape[0]) >= edge_margin_px for p in points])
    if keep.sum() < MIN_CHARUCO_CORNERS:
        return _rejected(frame_id, f"corners too close to the image edge: {keep.sum()} usable of {len(ids)}")
    points, ids = points[keep], ids[keep]
    objects = np.asarray(cv_board.getChessboardCorners(), dtype=np.float64)[ids]
    # sharpness over the edges between neighbouring detected corners
    cols_c = board.squares[0] - 1
    black = _black_squares(cv_board, tuple(board.squares), float(board.square_mm))
    where = {int(k): p for k, p in zip(ids, points)}
    a, b, left = [], [], []
    for k, p in where.items():
        i, j = k % cols_c, k // cols_c
        if i + 1 < cols_c and k + 1 in where:       # +X edge: left side is +Y, square (i + 1, j + 1)
            a.append(p); b.append(where[k + 1]); left.append(bool(black[j + 1, i + 1]))
        if k + cols_c in where:                     # +Y edge: left side is -X, square (i, j + 1)
            a.append(p); b.append(where[k + cols_c]); left.append(bool(black[j + 1, i]))
    width = _edge_width_px(gray.astype(np.float32), np.array(a).reshape(-1, 2), np.array(b).reshape(-1, 2),
                           np.array(left, bool))
    sharpness = None if width is None else 1.0 / max(width, 1e-6)
    if sharpness is not None and sharpness < min_sharpness:
        return _rejected(frame_id, f"blurred: sharpness {sharpness:.3f} < {min_sharpness:g} "
                                   f"(edges {width:.1f} px wide)", sharpness)
    return Detection(frame_id, points, objects, ids, None, sharpness)


# --- public API -----------------------------------------------------------------------

def detect_board(image: np.ndarray, board: Board, frame_id: str = "", *, method: str = DEFAULT_METHOD,
                 min_sharpness: float = DEFAULT_MIN_SHARPNESS, edge_margin_px: float = DEFAULT_EDGE_MARGIN_PX,
                 subpix_window: int | None = None, subpix_eps: float = DEFAULT_SUBPIX_EPS,
                 refine: str = DEFAULT_REFINE) -> Detection:
    """Detect the board in one image and label its corners in the physical board frame.

    ``method`` (checkerboards only): ``classic`` = findChessboardCorners + cornerSubPix, the default;
    ``sb`` = findChessboardCornersSB (EXHAUSTIVE | ACCURACY; finds boards whose outer squares are cut).
    Measured on the rendered ``paper`` capture (63 frames, 1280 x 1024, against the truth): classic
    0.029 px RMS per coordinate, unbiased, 23 ms a frame; SB 0.015 px with a 0.003-0.006 px bias,
    358 ms a frame. SB is the more accurate on clean renders, but at 15x the time it would break the
    station's 10 s detection-plus-solve budget and it misses one of opencv-left's 13 real frames,
    so classic is the default and SB is there when asked. ``quick``: classic without its full-resolution
    fallback on large images (a small or distant board is missed), for live views: the fallback's
    search can take seconds on a board cut by the image edge (7.3 s of CPU on paper-misaligned's
    camera z at main 30°, aux 10°, against 0.22 s at half scale).
    ``subpix_window``: cornerSubPix half window in px (default: 0.4 of the smallest corner spacing,
    2..11) and ``subpix_eps`` its stopping step, px; OpenCV's ``left_intrinsics.yml`` was made with
    11 and 0.1 (a window that large drifts on foreshortened views: left02). Raises ValueError for a checkerboard that cannot be
    oriented (columns + rows even) or an unknown method; every other problem is a rejected Detection.
    """
    if method not in METHODS:
        raise ValueError(f"unknown detection method {method!r}; choose one of {', '.join(METHODS)}")
    if refine not in REFINEMENTS:
        raise ValueError(f"unknown corner refinement {refine!r}; choose one of {', '.join(REFINEMENTS)}")
    if isinstance(board, CheckerboardSpec):
        require_orientable(board)
    elif not isinstance(board, CharucoSpec):
        raise TypeError(f"board must be a CheckerboardSpec or CharucoSpec, got {type(board).__name__}")
    gray = to_gray8(image)
    if isinstance(board, CheckerboardSpec):
        return _detect_checkerboard(gray, board, frame_id, method, min_sharpness, edge_margin_px,
                                    subpix_window, subpix_eps, refine)
    return _detect_charuco(gray, board, frame_id, min_sharpness, edge_margin_px)


ImageSource = np.ndarray | Callable[[], np.ndarray]


def detect_many(images: Iterable[tuple[str, ImageSource]] | Mapping[str, ImageSource], board: Board, *,
                workers: int | None = None, progress: Callable[[int, int], None] | None = None,
                **options) -> dict[str, Detection]:
    """Detect the board in many frames in parallel threads (OpenCV releases the GIL).

    ``images``: (frame id, image) pairs or a mapping; an image may be a zero-argument loader, called
    in the worker thread so reading and decoding run in parallel too (a loader's exception
    propagates). ``progress(done, total)`` is called in the caller's thread after each frame.
    ``options`` go to ``detect_board``. Returns {frame id: Detection} in input order.
    """
    items = list(images.items() if isinstance(images, Mapping) else images)
    ids = [fid for fid, _ in items]
    if len(set(ids)) != len(ids):
        dupes = sorted({f for f in ids if ids.count(f) > 1})
        raise ValueError(f"duplicate frame ids: {', '.join(dupes)}")
    if isinstance(board, CheckerboardSpec):
        require_orientable(board)              # fail once, before any thread starts
    method = options.get("method", DEFAULT_METHOD)
    if method not in METHODS:
        raise ValueError(f"unknown detection method {method!r}; choose one of {', '.join(METHODS)}")

    def one(frame_id: str, source: ImageSource) -> Detection:
        image = source() if callable(source) else source
        return detect_board(image, board, frame_id, **options)

    total = len(items)
    results: dict[str, Detection] = {}
    if progress:
        progress(0, total)
    n_workers = max(1, min(workers or os.cpu_count() or 1, total or 1))
    with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="detect") as pool:
        futures = {pool.submit(one, fid, src): fid for fid, src in items}
        try:
            for done, future in enumerate(as_completed(futures), start=1):
                results[futures[future]] = future.result()
                if progress:
                    progress(done, total)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return {fid: results[fid] for fid in ids}
