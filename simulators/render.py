"""The renderer: what camera k sees of the fixed board (checkerboard or ChArUco), LED beacons and the laser spot.

Each pixel takes the exact mean of the board's (piecewise constant) reflectance over its
footprint in the board plane: a box filter, not point or supersampled samples, so rendered
inner corners sit where the truth projection (``cv2.projectPoints``) puts them. Then a
Gaussian blur, the exposure gain, beacons and the laser spot, read noise and quantisation.
A camera's :class:`simulators.scene.OpticsSettings` (its ``optics``: ``sharp``, the default,
changes nothing; ``harsh`` or explicit settings) add uneven light on the board, defocus blur,
veiling glare (low contrast), vignetting and shot noise (:meth:`Renderer.render`).

Frames and units as ../shared/design/CONVENTIONS.md: the board (world) frame w has inner
corner (i, j) at (i·s, j·s, 0) mm (DATASET.md's physical board frame; for a ChArUco board,
OpenCV's board frame: squares over [0, cols·s] x [0, rows·s]); a camera pose is
(C_k^w, r_wk^w) with r_wk^w in mm; pixels follow OpenCV (centre of the top-left pixel at
(0, 0)). Intensities are digital numbers (DN) on the 8-bit scale 0..255, as in
:class:`simulators.scene.RenderSettings`; a 16-bit image is the same picture scaled by 257.

Method (per frame, after a per-camera cache of the undistorted rays of every pixel corner):
each corner ray is intersected with the plane Z_w = 0, which gives every pixel's footprint
as a quad (straight edges in the board plane: exact to second order in the pixel size).
Pixels whose quad lies in one cell of the colour grid, or in a block of cells of one colour,
take that colour. For the others, Green's theorem turns the area integral of the colour f
into the contour integral of G(x, y) dy, G(x, y) = ∫ f(x', y) dx' from the grid's left edge; each quad edge is split
at the grid lines it crosses, G is linear along each piece, and the midpoint rule is exact.
A ChArUco board is the same machinery on a finer, non-uniform grid: the squares' edges plus
the bit-cell edges of the markers (:func:`colour_grid`), laid out as OpenCV's CharucoBoard.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from simulators.scene import BoardTruth, OpticsSettings, RenderSettings, Scenario
from solver.camera import PinholeCamera
from solver.frames import Mat3, Vec3

FloatImage = NDArray[np.float64]

MAX_CROSSINGS = 8
"""Grid lines per axis that one pixel edge may cross and still be integrated exactly;
beyond that (far-away or grazing views, aliasing territory) a pixel takes the mean colour
of its four corners. The finest grid is a ChArUco board's (bit cells of marker_mm / 7 for
DICT_5X5: 1.6 mm on 11 mm markers): the fallback starts where a pixel edge spans more than
8 cells on the board, some 13 mm, i.e. about 20 m away at f = 1600 px (nearer at grazing
angles); every pose the station plans or the free captures draw is far inside that."""

BEACON_SIGMA_PX = 2.0
LASER_SIGMA_PX = 3.0
BEACON_PEAK = 0.95
"""A beacon's peak at exposure 1, as a fraction of full scale, over the background level."""
LASER_PEAK = 0.9
"""The laser spot's added peak at exposure 1, as a fraction of full scale."""
FULL_SCALE_DN = 255.0
"""Top of the 8-bit DN scale on which RenderSettings are given."""


# --- the board's colour grid ------------------------------------------------------------

@dataclass(frozen=True)
class ColourGrid:
    """The board's reflectance as a table over a rectilinear grid of the board plane, mm and DN.

    Breakpoints ``xb`` (nx,) and ``yb`` (ny,) in mm, board frame. Cell (i, j) of ``colour``
    ((ny + 1) x (nx + 1), indexed [j, i]) covers [xb[i-1], xb[i]) x [yb[j-1], yb[j]), with
    xb[-1] = -inf and xb[nx] = +inf; the outermost cells are background and extend to
    infinity. ``cum[j, i]`` = ∫ colour dx from xb[0] to the cell's left edge ``x_left[i]``
    (x_left[0] = xb[0], where G is extended linearly into the infinite cell).
    """

    xb: NDArray[np.float64]
    yb: NDArray[np.float64]
    colour: NDArray[np.float64]
    cum: NDArray[np.float64]
    x_left: NDArray[np.float64]

    def cell(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Cell indices (i, j) of board points (x, y) mm."""
        return np.searchsorted(self.xb, x, side="right"), np.searchsorted(self.yb, y, side="right")

    def primitive(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """G(x, y) = ∫ f(x', y) dx' from xb[0] to x, DN·mm (negative left of xb[0])."""
        i, j = self.cell(x, y)
        return self.cum[j, i] + self.colour[j, i] * (x - self.x_left[i])

    @cached_property
    def _label_sums(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Summed-area tables (ny + 2, nx + 2) of the cells' colour labels and their squares."""
        labels = np.unique(self.colour, return_inverse=True)[1].reshape(self.colour.shape).astype(np.int64)
        pad = ((1, 0), (1, 0))
        return (np.pad(labels.cumsum(0).cumsum(1), pad), np.pad((labels ** 2).cumsum(0).cumsum(1), pad))

    def uniform(self, i0: NDArray[np.intp], i1: NDArray[np.intp], j0: NDArray[np.intp],
                j1: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Whether every cell of the blocks [i0, i1] x [j0, j1] (inclusive) has one colour.

        Exact in integers: n Σl² = (Σl)² over a block of n colour labels l only if all are equal.
        """
        s1, s2 = self._label_sums

        def block(s: NDArray[np.int64]) -> NDArray[np.int64]:
            return s[j1 + 1, i1 + 1] - s[j0, i1 + 1] - s[j1 + 1, i0] + s[j0, i0]

        n = (i1 - i0 + 1).astype(np.int64) * (j1 - j0 + 1)
        return n * block(s2) == block(s1) ** 2


def board_colour(board: BoardTruth, settings: RenderSettings, x: NDArray[np.float64],
                 y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Reflectance in DN at board points (x, y) mm: squares (and markers), white margin, background.

    Checkerboard: squares cover X in [-s, cols·s), Y in [-s, rows·s); square [i s, (i+1) s) x
    [j s, (j+1) s) has the colour ``origin_square`` when i + j is even (the square at i = j = -1
    is the one diagonal to inner corner (0, 0)), the other colour when odd. ChArUco: see
    :func:`charuco_colour`. A white margin of ``border_squares``·s surrounds the squares;
    beyond it, ``background_dn``.
    """
    if board.type == "charuco":
        return charuco_colour(board, settings, x, y)
    s = board.square_mm
    cols, rows = board.inner_corners
    m = board.border_squares * s
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    in_squares = (x >= -s) & (x < cols * s) & (y >= -s) & (y < rows * s)
    in_board = (x >= -s - m) & (x < cols * s + m) & (y >= -s - m) & (y < rows * s + m)
    parity_even = (np.floor(x / s) + np.floor(y / s)) % 2 == 0
    origin_black = board.origin_square == "black"
    black = parity_even == origin_black
    square = np.where(black, settings.black_dn, settings.white_dn)
    return np.where(in_squares, square, np.where(in_board, settings.white_dn, settings.background_dn))


def _breakpoints(square_mm: float, inner: int, border_mm: float) -> NDArray[np.float64]:
    """Grid lines along one axis, mm: the margin's outer edges and the squares' edges."""
    lines = square_mm * np.arange(-1, inner + 1, dtype=float)
    if border_mm > 0:
        lines = np.concatenate([[lines[0] - border_mm], lines, [lines[-1] + border_mm]])
    return lines


def _grid_from(board: BoardTruth, settings: RenderSettings, xb: NDArray[np.float64],
               yb: NDArray[np.float64]) -> ColourGrid:
    """The ColourGrid over breakpoints (xb, yb): each cell's colour is the board's at its centre."""
    if not (np.all(np.diff(xb) > 0) and np.all(np.diff(yb) > 0)):
        raise ValueError("colour grid breakpoints must increase strictly")
    s = board.square_mm

    def centres(b: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([[b[0] - s], 0.5 * (b[:-1] + b[1:]), [b[-1] + s]])

    cx, cy = np.meshgrid(centres(xb), centres(yb))
    colour = board_colour(board, settings, cx, cy)
    widths = np.concatenate([[0.0], np.diff(xb), [0.0]])  # cell 0 and the last: integrated from their left edge
    cum = np.concatenate([np.zeros((colour.shape[0], 1)), np.cumsum(colour * widths, axis=1)[:, :-1]], axis=1)
    x_left = np.concatenate([[xb[0]], xb])
    return ColourGrid(xb, yb, colour, cum, x_left)


def colour_grid(board: BoardTruth, settings: RenderSettings) -> ColourGrid:
    """The board's :class:`ColourGrid`; a fractional ``border_squares`` is exact too.

    Checkerboard: the squares' edges and the margin's. ChArUco: the squares' edges, in every
    square the edges of its marker's bit cells (all markers of a column, or a row, share them:
    each marker is centred in its square), and the margin's; a non-uniform rectilinear grid.
    """
    if board.border_squares < 0:
        raise ValueError(f"border_squares must be >= 0, got {board.border_squares}")
    s = board.square_mm
    if board.type == "charuco":
        cols, rows = board.squares
        border = board.border_squares * s
        xb = _charuco_breakpoints(s, board.marker_mm, _charuco_layout(board).cells, cols, border)
        yb = _charuco_breakpoints(s, board.marker_mm, _charuco_layout(board).cells, rows, border)
        return _grid_from(board, settings, xb, yb)
    cols, rows = board.inner_corners
    xb = _breakpoints(s, cols, board.border_squares * s)
    yb = _breakpoints(s, rows, board.border_squares * s)
    return _grid_from(board, settings, xb, yb)


# --- ChArUco ------------------------------------------------------------------------------

@dataclass(frozen=True)
class CharucoLayout:
    """OpenCV's layout of a ChArUco board: which squares are black, which hold which marker.

    ``black`` (rows, cols) bool, indexed [j, i] for the square [i s, (i+1) s) x [j s, (j+1) s);
    ``marker`` (rows, cols) int: the index into ``ids`` / ``bits`` of the marker in that
    square, -1 for none; ``ids`` (M,) the markers' dictionary ids; ``bits`` (M, n, n) bool,
    True = white, indexed [row, column] of bit cells from the marker's first corner (row along
    +Y, column along +X), border cells included (n = markerSize + 2).
    """

    black: NDArray[np.bool_]
    marker: NDArray[np.intp]
    ids: NDArray[np.intp]
    bits: NDArray[np.bool_]

    @property
    def cells(self) -> int:
        return int(self.bits.shape[1])


def _charuco_layout(board: BoardTruth) -> CharucoLayout:
    return _charuco_layout_cached(tuple(board.squares), float(board.square_mm), float(board.marker_mm),
                                  str(board.dictionary))


@lru_cache(maxsize=16)
def _charuco_layout_cached(squares: tuple[int, int], square_mm: float, marker_mm: float,
                           dictionary: str) -> CharucoLayout:
    """Read the layout off OpenCV's CharucoBoard (marker object points and ids, marker images)."""
    cols, rows = squares
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cv_board = cv2.aruco.CharucoBoard(squares, square_mm, marker_mm, d)
    if cv_board.getLegacyPattern():
        raise ValueError("legacy ChArUco pattern not supported")
    n = d.markerSize + 2
    offset = 0.5 * (square_mm - marker_mm)
    ids = np.asarray(cv_board.getIds(), dtype=np.intp).ravel()
    marker = np.full((rows, cols), -1, dtype=np.intp)
    tol = 1e-4 * square_mm
    for k, corners in enumerate(cv_board.getObjPoints()):
        c = np.asarray(corners, dtype=float).reshape(4, 3)
        i, j = (int(v) for v in np.floor(c[:, :2].mean(axis=0) / square_mm))
        x0, y0 = i * square_mm + offset, j * square_mm + offset
        want = np.array([[x0, y0], [x0 + marker_mm, y0], [x0 + marker_mm, y0 + marker_mm], [x0, y0 + marker_mm]])
        if not (0 <= i < cols and 0 <= j < rows) or np.abs(c[:, :2] - want).max() > tol or marker[j, i] >= 0:
            raise ValueError(f"unexpected ChArUco marker placement for id {ids[k]}: {c[:, :2].tolist()}")
        marker[j, i] = k
    px = 8  # pixels per bit cell of the marker image; sampled at cell centres
    bits = np.stack([d.generateImageMarker(int(m), n * px, borderBits=1)[px // 2::px, px // 2::px] > 127
                     for m in ids]).reshape(-1, n, n)
    jj, ii = np.indices((rows, cols))
    black = (ii + jj) % 2 == 0  # OpenCV's (non-legacy) layout: the square at the origin is black
    if np.any(black & (marker >= 0)) or np.any(~black & (marker < 0)):
        raise ValueError("ChArUco layout: markers are not exactly in the white squares")
    return CharucoLayout(black, marker, ids, bits)


def _charuco_breakpoints(square_mm: float, marker_mm: float, cells: int, count: int,
                         border_mm: float) -> NDArray[np.float64]:
    """Grid lines along one axis of a ChArUco board, mm: margin, squares, bit-cell edges."""
    offset = 0.5 * (square_mm - marker_mm)
    within = np.concatenate([[0.0], offset + marker_mm * np.arange(cells + 1) / cells])
    lines = (square_mm * np.arange(count)[:, None] + within[None, :]).ravel()
    lines = np.concatenate([lines, [count * square_mm]])
    if border_mm > 0:
        lines = np.concatenate([[-border_mm], lines, [count * square_mm + border_mm]])
    return lines


def charuco_colour(board: BoardTruth, settings: RenderSettings, x: NDArray[np.float64],
                   y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Reflectance in DN at board points (x, y) mm of a ChArUco board, OpenCV's board frame.

    Squares cover [0, cols·s) x [0, rows·s); the square at the origin is black and the colours
    alternate; each white square holds its marker (side ``marker_mm``, centred), whose bit
    cells are white (1) or black (0). White margin and background as for checkerboards.
    """
    layout = _charuco_layout(board)
    s, mk = board.square_mm, board.marker_mm
    cols, rows = board.squares
    n = layout.cells
    m = board.border_squares * s
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    in_squares = (x >= 0) & (x < cols * s) & (y >= 0) & (y < rows * s)
    in_board = (x >= -m) & (x < cols * s + m) & (y >= -m) & (y < rows * s + m)
    i = np.clip(np.floor(x / s), 0, cols - 1).astype(np.intp)
    j = np.clip(np.floor(y / s), 0, rows - 1).astype(np.intp)
    white = ~layout.black[j, i]
    k = layout.marker[j, i]
    offset = 0.5 * (s - mk)
    u = np.floor((x - i * s - offset) * (n / mk))
    v = np.floor((y - j * s - offset) * (n / mk))
    in_marker = (k >= 0) & (u >= 0) & (u < n) & (v >= 0) & (v < n)
    bit = layout.bits[np.maximum(k, 0), np.clip(v, 0, n - 1).astype(np.intp), np.clip(u, 0, n - 1).astype(np.intp)]
    white = np.where(in_marker, bit, white)
    square = np.where(white, settings.white_dn, settings.black_dn)
    return np.where(in_squares, square, np.where(in_board, settings.white_dn, settings.background_dn))


# --- per-camera cache -------------------------------------------------------------------

def pixel_corner_rays(camera: PinholeCamera) -> NDArray[np.float64]:
    """Undistorted normalised rays (x/z, y/z) of every pixel corner, (H+1, W+1, 2).

    Corner (r, c) is at pixel coordinates (c - 0.5, r - 0.5) (OpenCV pixel centres are
    integers); round-trip error to cv2.projectPoints about 1e-9 px.
    """
    u = np.arange(camera.width + 1, dtype=np.float64) - 0.5
    v = np.arange(camera.height + 1, dtype=np.float64) - 0.5
    uu, vv = np.meshgrid(u, v)
    rays = camera.normalized_rays(np.stack([uu, vv], axis=-1).reshape(-1, 2))
    return rays.reshape(camera.height + 1, camera.width + 1, 2)


# --- per-frame geometry -----------------------------------------------------------------

def corners_on_board(ray_x: NDArray[np.float64], ray_y: NDArray[np.float64], C_k_w: Mat3,
                     r_wk_w: Vec3) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Where the pixel-corner rays (x/z, y/z, 1) in the camera frame, each (H+1, W+1), meet Z_w = 0.

    A ray's world point is r_wk^w + lambda C_k^w (x, y, 1). Returns (X, Y) mm in the board
    frame and a mask of the rays that hit the plane in front of the camera (lambda > 0)
    while the camera is on the board's visible side (r_wk^w z < 0).
    """
    C = np.asarray(C_k_w, dtype=float)
    r = np.asarray(r_wk_w, dtype=float)
    dz = C[2, 0] * ray_x + C[2, 1] * ray_y + C[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -r[2] / dz
    valid = np.isfinite(lam) & (lam > 0) & (r[2] < 0)
    lam[~valid] = 0.0
    X = (C[0, 0] * ray_x + C[0, 1] * ray_y + C[0, 2]) * lam + r[0]
    Y = (C[1, 0] * ray_x + C[1, 1] * ray_y + C[1, 2]) * lam + r[1]
    return X, Y, valid


def _quad_corners(a: NDArray, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray:
    """Values of a corner array (H+1, W+1) at the 4 corners of pixels (rows, cols), (N, 4),
    in the order top-left, top-right, bottom-right, bottom-left."""
    return np.stack([a[rows, cols], a[rows, cols + 1], a[rows + 1, cols + 1], a[rows + 1, cols]], axis=1)


def _crossing_params(p0: NDArray[np.float64], p1: NDArray[np.float64], c0: NDArray[np.intp],
                     c1: NDArray[np.intp], lines: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Parameters t in [0, 1] (E, k) where edges p0 -> p1 (one coordinate) cross grid ``lines``;
    cell indices c0, c1 of the ends; unused slots are 1."""
    lo = np.minimum(c0, c1)
    n = np.abs(c1 - c0)
    m = lo[:, None] + np.arange(k)[None, :]
    used = np.arange(k)[None, :] < n[:, None]
    line = lines[np.clip(m, 0, len(lines) - 1)]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (line - p0[:, None]) / (p1 - p0)[:, None]
    return np.where(used, np.clip(t, 0.0, 1.0), 1.0)


def exact_pixel_means(grid: ColourGrid, qx: NDArray[np.float64], qy: NDArray[np.float64], qi: NDArray[np.intp],
                      qj: NDArray[np.intp], k: int) -> NDArray[np.float64]:
    """Exact mean colour (DN) over quads (N, 4) of board points mm, by Green's theorem.

    ``qi``, ``qj`` are the corners' cell indices; every edge must cross at most ``k`` grid
    lines per axis. Mean = ∮ G dy / ∮ x dy, both over the same closed polygon.
    """
    x0, y0 = qx.ravel(), qy.ravel()
    x1, y1 = np.roll(qx, -1, axis=1).ravel(), np.roll(qy, -1, axis=1).ravel()
    i0, j0 = qi.ravel(), qj.ravel()
    i1, j1 = np.roll(qi, -1, axis=1).ravel(), np.roll(qj, -1, axis=1).ravel()
    t = np.concatenate([
        np.zeros((x0.size, 1)),
        _crossing_params(x0, x1, i0, i1, grid.xb, k),
        _crossing_params(y0, y1, j0, j1, grid.yb, k),
        np.ones((x0.size, 1)),
    ], axis=1)
    t.sort(axis=1)
    tm = 0.5 * (t[:, 1:] + t[:, :-1])
    dt = t[:, 1:] - t[:, :-1]
    ex, ey = (x1 - x0)[:, None], (y1 - y0)[:, None]
    xm, ym = x0[:, None] + tm * ex, y0[:, None] + tm * ey
    flux = (grid.primitive(xm, ym) * dt * ey).sum(axis=1).reshape(qx.shape).sum(axis=1)
    area = (0.5 * (x0 + x1) * (y1 - y0)).reshape(qx.shape).sum(axis=1)
    return flux / area


def board_image(grid: ColourGrid, X: NDArray[np.float64], Y: NDArray[np.float64], valid: NDArray[np.bool_],
                background_dn: float) -> FloatImage:
    """Pixel-area means (H, W) DN of the board's colour, from the pixel corners' board points
    (X, Y) mm (H+1, W+1) and their validity mask. Pixels with an invalid corner show background."""
    ci, cj = grid.cell(X, Y)
    code = cj * grid.colour.shape[1] + ci  # one number per cell: index into the flat colour table
    tl = code[:-1, :-1]
    same = (tl == code[:-1, 1:]) & (tl == code[1:, 1:]) & (tl == code[1:, :-1])
    ok = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, 1:] & valid[1:, :-1]
    image = np.where(ok, grid.colour.ravel()[tl], background_dn)
    rows, cols = np.nonzero(ok & ~same)
    if rows.size == 0:
        return image
    # A quad lies inside the block of cells spanned by its corners' cells: one colour there, no integral.
    flat_index = rows * X.shape[1] + cols
    corners = (flat_index, flat_index + 1, flat_index + X.shape[1] + 1, flat_index + X.shape[1])
    ki = [ci.ravel().take(k) for k in corners]
    kj = [cj.ravel().take(k) for k in corners]
    lo_i, hi_i = np.minimum(np.minimum(ki[0], ki[1]), np.minimum(ki[2], ki[3])), np.maximum(np.maximum(ki[0], ki[1]), np.maximum(ki[2], ki[3]))
    lo_j, hi_j = np.minimum(np.minimum(kj[0], kj[1]), np.minimum(kj[2], kj[3])), np.maximum(np.maximum(kj[0], kj[1]), np.maximum(kj[2], kj[3]))
    keep = ~grid.uniform(lo_i, hi_i, lo_j, hi_j)
    rows, cols = rows[keep], cols[keep]
    if rows.size == 0:
        return image
    qi = np.stack([k[keep] for k in ki], axis=1)
    qj = np.stack([k[keep] for k in kj], axis=1)
    span = np.maximum(np.abs(qi - np.roll(qi, -1, axis=1)).max(axis=1), np.abs(qj - np.roll(qj, -1, axis=1)).max(axis=1))
    exact = span <= MAX_CROSSINGS
    if not exact.all():  # fallback: the mean colour of the four corners
        fr, fc = rows[~exact], cols[~exact]
        image[fr, fc] = grid.colour[_quad_corners(cj, fr, fc), _quad_corners(ci, fr, fc)].mean(axis=1)
        rows, cols, qi, qj, span = rows[exact], cols[exact], qi[exact], qj[exact], span[exact]
    # Group by how many lines an edge crosses, so that the common single crossings stay cheap.
    for k_lo, k_hi in ((0, 1), (1, 2), (2, MAX_CROSSINGS)):
        sel = (span > k_lo) & (span <= k_hi)
        if sel.any():
            r, c = rows[sel], cols[sel]
            image[r, c] = exact_pixel_means(grid, _quad_corners(X, r, c), _quad_corners(Y, r, c), qi[sel], qj[sel], k_hi)
    return image


# --- spots --------------------------------------------------------------------------------

def add_gaussian_spot(image: FloatImage, uv: NDArray[np.float64], sigma_px: float, peak_dn: float) -> None:
    """Add, in place, a pixel-area-integrated Gaussian of peak ``peak_dn`` DN centred at pixel ``uv``."""
    h, w = image.shape
    half = int(np.ceil(5 * sigma_px))
    u0, v0 = int(np.floor(uv[0])) - half, int(np.floor(uv[1])) - half
    u = np.arange(max(u0, 0), min(u0 + 2 * half + 2, w))
    v = np.arange(max(v0, 0), min(v0 + 2 * half + 2, h))
    if u.size == 0 or v.size == 0:
        return
    norm = np.sqrt(2 * np.pi) * sigma_px

    def profile(p: NDArray[np.intp], centre: float) -> NDArray[np.float64]:
        return norm * (ndtr((p + 0.5 - centre) / sigma_px) - ndtr((p - 0.5 - centre) / sigma_px))

    image[v[0]:v[-1] + 1, u[0]:u[-1] + 1] += peak_dn * np.outer(profile(v, uv[1]), profile(u, uv[0]))


def occluded_by_board(board: BoardTruth, points_w: NDArray[np.float64], r_wk_w: Vec3) -> NDArray[np.bool_]:
    """Which world points (N, 3) mm the board (squares and margin) hides from a camera at r_wk_w."""
    r = np.asarray(r_wk_w, dtype=float)
    p = np.asarray(points_w, dtype=float).reshape(-1, 3)
    crosses = p[:, 2] * r[2] < 0  # the segment camera -> point crosses Z_w = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = r[2] / (r[2] - p[:, 2])
    hit = r[None, :2] + f[:, None] * (p[:, :2] - r[None, :2])
    m = board.border_squares * board.square_mm
    outline = board.outline_w()
    (x0, y0), (x1, y1) = outline[:, :2].min(axis=0) - m, outline[:, :2].max(axis=0) + m
    inside = (hit[:, 0] >= x0) & (hit[:, 0] <= x1) & (hit[:, 1] >= y0) & (hit[:, 1] <= y1)
    return crosses & inside


# --- the renderer -------------------------------------------------------------------------

def _scene_key(*inputs: object) -> tuple:
    """Exact identity of a scene's inputs (numbers and arrays by their bytes): equal keys, equal light."""
    arrays = [None if i is None else np.asarray(i, dtype=float) for i in inputs]
    return tuple(None if a is None else (a.shape, a.tobytes()) for a in arrays)


class Renderer:
    """Renders camera images of a :class:`~simulators.scene.Scenario`'s board, beacons and laser.

    The undistorted pixel-corner rays of each camera are computed once (about 0.1-0.2 s
    for 1280 x 1024) on first use and reused for every frame. The light reaching each camera's
    sensor (everything before shot and read noise) is kept for the last scene it saw, so a camera
    grabbing a still scene again only draws fresh noise: a still scene's frames are as
    independent as before, at a fraction of the cost (a live view, a stillness check).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.settings: RenderSettings = scenario.render
        self.grid = colour_grid(scenario.board, scenario.render)
        self._rays: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        self._last_scene: dict[str, tuple[tuple, FloatImage]] = {}

    def rays(self, camera_id: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Cached undistorted pixel-corner rays of camera ``camera_id``: x/z and y/z, each (H+1, W+1)."""
        if camera_id not in self._rays:
            rays = pixel_corner_rays(self.scenario.camera(camera_id).pinhole)
            self._rays[camera_id] = (np.ascontiguousarray(rays[..., 0]), np.ascontiguousarray(rays[..., 1]))
        return self._rays[camera_id]

    def render(self, camera_id: str, C_k_w: np.ndarray, r_wk_w: np.ndarray, rng: np.random.Generator, *,
               exposure: float = 1.0, laser_spot_w: np.ndarray | None = None,
               beacons_w: np.ndarray | None = None, blur_sigma_px: float | None = None,
               board: bool = True) -> np.ndarray:
        """The image (height, width) camera ``camera_id`` takes at pose (C_k^w, r_wk^w mm).

        ``exposure`` multiplies all light (board, beacons, laser); the scene saturates at full
        scale. ``beacons_w`` (N, 3) mm: LED beacons, each a Gaussian blob of sigma 2 px at
        its projection, peak about 95 % of full scale over the background at exposure 1,
        drawn when in front of the camera and not hidden behind the board. ``laser_spot_w``
        (3,) mm: the laser's spot on the board, a Gaussian of sigma 3 px, drawn when the
        board's front is seen. ``blur_sigma_px`` overrides the settings' and the optics' blur (0: none).
        ``board=False``: the board is taken down (nothing of it drawn, nothing hidden by it).
        Read noise (DN, from ``rng``) and quantisation last. Returns uint8, or uint16 scaled
        to 0..65535 when ``bit_depth`` is 16.
        """
        key = _scene_key(C_k_w, r_wk_w, exposure, laser_spot_w, beacons_w, blur_sigma_px, board)
        last = self._last_scene.get(camera_id)
        if last is not None and last[0] == key:
            return self._digitise(last[1], rng, self.scenario.camera(camera_id).optics_settings)
        image = self._scene(camera_id, C_k_w, r_wk_w, exposure=exposure, laser_spot_w=laser_spot_w,
                            beacons_w=beacons_w, blur_sigma_px=blur_sigma_px, board=board)
        image.flags.writeable = False  # shared by the grabs of this scene: never changed in place
        self._last_scene[camera_id] = (key, image)
        return self._digitise(image, rng, self.scenario.camera(camera_id).optics_settings)

    def _scene(self, camera_id: str, C_k_w: np.ndarray, r_wk_w: np.ndarray, *, exposure: float,
               laser_spot_w: np.ndarray | None, beacons_w: np.ndarray | None, blur_sigma_px: float | None,
               board: bool) -> FloatImage:
        """The light on camera ``camera_id``'s sensor (DN, 8-bit scale, float), before shot and read noise."""
        st = self.settings
        truth = self.scenario.camera(camera_id)
        cam, optics = truth.pinhole, truth.optics_settings
        C = np.asarray(C_k_w, dtype=float)
        r = np.asarray(r_wk_w, dtype=float).ravel()
        if board:
            X, Y, valid = corners_on_board(*self.rays(camera_id), C, r)
            image = board_image(self.grid, X, Y, valid, st.background_dn)
            if optics.illumination_gradient > 0:
                image = image * self._illumination(optics, X, Y, valid)
        else:
            image = np.full((cam.height, cam.width), float(st.background_dn))
        lens_blur = st.blur_sigma_px if optics.blur_sigma_px is None else optics.blur_sigma_px
        image = self._blur(image, lens_blur if blur_sigma_px is None else blur_sigma_px)
        if optics.contrast < 1:
            mid = 0.5 * (st.black_dn + st.white_dn)
            image = mid + optics.contrast * (image - mid)
        if optics.vignetting > 0:
            image = image * self._vignetting(camera_id, optics.vignetting)
        image = np.minimum(image * exposure, FULL_SCALE_DN)
        if beacons_w is not None and len(beacons_w):
            self._draw_beacons(image, cam, C, r, np.asarray(beacons_w, dtype=float).reshape(-1, 3), exposure,
                               occluding_board=board)
        if laser_spot_w is not None and board and r[2] < 0:
            self._draw_points(image, cam, C, r, np.asarray(laser_spot_w, dtype=float).reshape(1, 3),
                              LASER_SIGMA_PX, LASER_PEAK * FULL_SCALE_DN * exposure)
        return np.minimum(image, FULL_SCALE_DN)

    def _illumination(self, optics: OpticsSettings, X: FloatImage, Y: FloatImage,
                      valid: NDArray[np.bool_]) -> FloatImage:
        """The light on the board at each pixel's footprint (H, W), relative: 1 ± g, linear in the board
        plane along ``illumination_direction_deg`` from X_w, ±g at the ends of the board's margin.
        Pixels whose footprint misses the board plane get 1."""
        a = np.radians(optics.illumination_direction_deg)
        d = np.array([np.cos(a), np.sin(a)])
        board = self.scenario.board
        m = board.border_squares * board.square_mm
        outline = board.outline_w()[:, :2]
        lo, hi = outline.min(axis=0) - m, outline.max(axis=0) + m
        centre, half = 0.5 * (lo + hi), 0.5 * float(np.abs(d) @ (hi - lo))
        cx = 0.25 * (X[:-1, :-1] + X[:-1, 1:] + X[1:, 1:] + X[1:, :-1])   # footprint centres, mm
        cy = 0.25 * (Y[:-1, :-1] + Y[:-1, 1:] + Y[1:, 1:] + Y[1:, :-1])
        along = np.clip(((cx - centre[0]) * d[0] + (cy - centre[1]) * d[1]) / half, -1.0, 1.0)
        ok = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, 1:] & valid[1:, :-1]
        return np.where(ok, 1.0 + optics.illumination_gradient * along, 1.0)

    def _vignetting(self, camera_id: str, v: float) -> FloatImage:
        """Relative brightness (H, W): 1 - v (r / r_corner)² about the principal point (cx, cy)."""
        cam = self.scenario.camera(camera_id)
        u = np.arange(cam.width, dtype=float) - cam.cx
        w = np.arange(cam.height, dtype=float) - cam.cy
        corners_sq = max(a * a + b * b for a in (u[0], u[-1]) for b in (w[0], w[-1]))
        return 1.0 - v * (w[:, None] ** 2 + u[None, :] ** 2) / corners_sq

    @staticmethod
    def _blur(image: FloatImage, sigma_px: float) -> FloatImage:
        """Symmetric Gaussian blur (sigma px); mirrors at the sensor edge."""
        if sigma_px <= 0:
            return image
        return cv2.GaussianBlur(image, (0, 0), sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_REFLECT)

    def _draw_beacons(self, image: FloatImage, cam: PinholeCamera, C: Mat3, r: Vec3, beacons_w: NDArray[np.float64],
                      exposure: float, occluding_board: bool = True) -> None:
        visible = (~occluded_by_board(self.scenario.board, beacons_w, r) if occluding_board
                   else np.ones(len(beacons_w), dtype=bool))
        peak = (BEACON_PEAK * FULL_SCALE_DN - self.settings.background_dn) * exposure
        self._draw_points(image, cam, C, r, beacons_w[visible], BEACON_SIGMA_PX, peak)

    @staticmethod
    def _draw_points(image: FloatImage, cam: PinholeCamera, C: Mat3, r: Vec3, points_w: NDArray[np.float64],
                     sigma_px: float, peak_dn: float) -> None:
        """Add a Gaussian spot at the exact projection of each world point (N, 3) mm in front."""
        if len(points_w) == 0:
            return
        uv, in_front = cam.project_world(points_w, C, r)
        near = cam.inside(uv, margin_px=-5 * sigma_px)
        for p in uv[in_front & near]:
            add_gaussian_spot(image, p, sigma_px, peak_dn)

    def _digitise(self, image: FloatImage, rng: np.random.Generator,
                  optics: OpticsSettings | None = None) -> np.ndarray:
        """Shot noise (when the optics give e-/DN), read noise (DN, 8-bit scale), then rounding and
        clipping to the bit depth."""
        st = self.settings
        scale = 257.0 if st.bit_depth == 16 else 1.0
        if optics is not None and optics.electrons_per_dn is not None:
            g = optics.electrons_per_dn
            image = rng.poisson(np.maximum(image, 0.0) * g) / g
        read_noise = st.read_noise_dn if optics is None or optics.read_noise_dn is None else optics.read_noise_dn
        if read_noise > 0:
            image = image + read_noise * rng.standard_normal(image.shape)
        top = 65535 if st.bit_depth == 16 else 255
        out = np.clip(np.rint(image * scale), 0, top)
        return out.astype(np.uint16 if st.bit_depth == 16 else np.uint8)
