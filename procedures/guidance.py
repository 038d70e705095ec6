"""Technician guidance for the CPC station: levelling, laser alignment, free-frame coverage, verification.

Pure functions and small dataclasses (no I/O, no device calls): the procedures feed them what
the devices measured and show the technician what they return.

Frames and units as ../shared/design/CONVENTIONS.md: w is the board (world) frame, t the
turntable base, b the body; ``C_a_b`` maps frame a to frame b; Euler 2-1-3
C = R3(psi) R1(phi) R2(theta). Lengths in mm, angles in degrees at every interface (radians
only inside), pixels in OpenCV's convention (centre of the top-left pixel at (0, 0)), image
intensities in DN on the 8-bit scale (a 16-bit image is read as DN x 257).

The station (paper Appendix A.3): the board hangs above the turntable, its front (the
squares) facing down to the cameras, its back facing up; gravity is -Z_t. "Up", "raise" and
"lower" below are meant in the lab: against and along gravity.

1. Levelling (A.3 step 1, f_tz = f_wz): :func:`levelling_guidance`.
2. Laser alignment (A.3 step 2): :func:`find_laser_spot`, :func:`board_background`,
   :func:`locate_spot_on_board`, :func:`spot_on_board`, :func:`fit_trace`,
   :func:`laser_guidance`, :func:`aux_axis_on_board`.
3. Free-frame coverage, as ROS camera_calibration judges it: :func:`frame_parameters`,
   :func:`is_novel`, :func:`is_still`, :class:`Coverage`.
4. Verification on held-back turntable frames: :func:`reprojection_errors`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.accelerometer import Tilt
from solver.dataset import CharucoSpec, CheckerboardSpec, ResultDocument
from solver.detection import Detection
from solver.frames import C_b_t, Kinematics, camera_pose_in_world, pose_to_rvec_tvec, rotvec_to_matrix
from solver.model import FrameObservation

ARCSEC_PER_DEG = 3600.0
FULL_SCALE_DN = 255.0
"""Top of the 8-bit DN scale every intensity here is given on."""
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)


# =============================================================================================
# 1. Levelling
# =============================================================================================

@dataclass(frozen=True)
class LevellingGuidance:
    """How far the board is from level with the turntable's mounting surface, and what to do.

    ``about_x_*``/``about_y_*``: the tilt of the board's back minus the tilt of the mounting
    surface, about the board's X_w and Y_w axes (sensor axes, see :func:`levelling_guidance`);
    positive about X: the board's +Y edge is higher than level-with-the-surface; positive
    about Y: its +X edge is lower. ``tilt_arcsec`` is their root sum square, to first order the
    angle between Z_w and Z_t. ``turn_deg`` = (dx, dy, 0) is the small rotation, degrees about
    the board's own X_w, Y_w, Z_w axes (a rotation vector, as ``Lab.turn_board(turn_deg,
    about="board")`` takes it), that levels the board to first order.
    """

    about_x_deg: float
    about_y_deg: float
    about_x_arcsec: float
    about_y_arcsec: float
    tilt_arcsec: float
    tolerance_arcsec: float
    within_tolerance: bool
    turn_deg: tuple[float, float, float]
    instructions: tuple[str, ...]

    @property
    def instruction(self) -> str:
        """All instructions in one line."""
        return "; ".join(self.instructions)


def _fmt_angle(deg: float) -> str:
    """'-0.0120° (-43.2″)'."""
    return f"{deg:+.4f}° ({deg * ARCSEC_PER_DEG:+.1f}″)"


def levelling_guidance(surface: Tilt, board: Tilt, tolerance_arcsec: float) -> LevellingGuidance:
    """Levelling figure and instruction (paper A.3 step 1: make f_tz = f_wz).

    ``surface``: the accelerometer's tilt (drivers.accelerometer.tilt, degrees) lying on the
    turntable's mounting surface with both axes at 0 (body axes = turntable axes);
    ``board``: its tilt lying on the board's back. Assumption, which the technician must
    follow: the sensor is laid down with the same heading on both, its X axis along X_t on the
    surface and along X_w (the board's columns direction) on the board, z up. The two headings
    then differ by the board's yaw ψ, which costs |surface tilt| x sin|ψ|: nothing on a
    levelled turntable (the surface reads level), 2.9″ for a surface 36″ off level with ψ =
    4.5°; where it matters, align the yaw (step 2) and level again.

    The figure is board minus surface, about the board's X_w and Y_w (degrees and arcsec):
    for small angles, positive about X means the board's +Y edge stands higher than it would
    if the board were parallel to the surface, positive about Y that its +X edge stands lower
    (drivers.accelerometer.tilt's signs). Comparing tilts rather than f_z is the sound reading
    of f_tz = f_wz: f_z = g cos(tilt) changes only to second order.

    The correction turns the board by (-about_x, -about_y) about its own X_w and Y_w axes:
    ``turn_deg`` = (dx, dy, 0), a rotation vector in degrees, as ``Lab.turn_board(turn_deg,
    about="board")`` takes it. It is exact to first order; from a few degrees of tilt a second
    reading and turn brings it under an arcsec. ``within_tolerance``: the total tilt
    (root sum square of the two) is at most ``tolerance_arcsec``.
    """
    if not tolerance_arcsec > 0:
        raise ValueError(f"tolerance_arcsec must be > 0, got {tolerance_arcsec}")
    values = (surface.about_x_deg, surface.about_y_deg, board.about_x_deg, board.about_y_deg)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"tilts must be finite, got surface={surface}, board={board}")
    dx = board.about_x_deg - surface.about_x_deg
    dy = board.about_y_deg - surface.about_y_deg
    total = math.hypot(dx, dy) * ARCSEC_PER_DEG
    within = total <= tolerance_arcsec
    turn = (-dx, -dy, 0.0)
    lines: list[str] = []
    if within:
        lines.append(f"level: the board is within {total:.1f}″ of the mounting surface "
                     f"(tolerance {tolerance_arcsec:g}″)")
    else:
        # Report every axis that holds a noticeable part of the error (a quarter of the tolerance).
        if abs(dx) * ARCSEC_PER_DEG > 0.25 * tolerance_arcsec:
            edge = "lower its +Y edge (raise its -Y edge)" if turn[0] < 0 else "raise its +Y edge (lower its -Y edge)"
            lines.append(f"turn the board about its X axis by {_fmt_angle(turn[0])}: {edge}")
        if abs(dy) * ARCSEC_PER_DEG > 0.25 * tolerance_arcsec:
            # A positive turn about +Y_w carries +X_w towards -Z_w: down.
            edge = "lower its +X edge (raise its -X edge)" if turn[1] > 0 else "raise its +X edge (lower its -X edge)"
            lines.append(f"turn the board about its Y axis by {_fmt_angle(turn[1])}: {edge}")
        lines.append(f"then read the board again (now {total:.1f}″ off, tolerance {tolerance_arcsec:g}″)")
    return LevellingGuidance(dx, dy, dx * ARCSEC_PER_DEG, dy * ARCSEC_PER_DEG, total, float(tolerance_arcsec),
                             within, turn, tuple(lines))


# =============================================================================================
# 2. Laser trace
# =============================================================================================

@dataclass(frozen=True)
class Spot:
    """A laser spot found in an image.

    ``u_px``, ``v_px``: sub-pixel centroid (OpenCV pixel convention). ``peak_dn``: the highest
    value in the spot (8-bit DN scale); ``excess_dn``: that peak above the reference it was
    measured against (the local background, or the board's white); ``saturated_px``: pixels
    at full scale in the spot; ``area_px``: pixels that carry weight in the centroid;
    ``radius_px``: RMS radius of the weights; ``confidence`` in 0..1 (strength x uniqueness x
    roundness, see :func:`find_laser_spot`); ``reference``: ``"background"`` when measured
    against a given background image, ``"white"`` when against the board's white level.
    """

    u_px: float
    v_px: float
    peak_dn: float
    excess_dn: float
    saturated_px: int
    area_px: int
    radius_px: float
    confidence: float
    reference: str

    @property
    def uv(self) -> NDArray[np.float64]:
        return np.array([self.u_px, self.v_px])


def _dn8(image: ArrayLike, full_scale: float | None) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The image on the 8-bit DN scale (float) and its saturation mask."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"want a 2-D grey image, got shape {np.shape(image)}")
    if full_scale is None:
        if img.dtype == np.uint8:
            full_scale = 255.0
        elif img.dtype == np.uint16:
            full_scale = 65535.0
        else:
            full_scale = FULL_SCALE_DN  # float images: taken as on the 8-bit scale
    if not full_scale > 0:
        raise ValueError(f"full_scale must be > 0, got {full_scale}")
    f = img.astype(np.float64)
    saturated = f >= full_scale * (1.0 - 1e-9)
    return f * (FULL_SCALE_DN / full_scale), saturated


def find_laser_spot(image: ArrayLike, *, exclude: ArrayLike | None = None, background: ArrayLike | None = None,
                    min_peak_dn: float = 20.0, window_px: float = 14.0, floor_dn: float = 8.0,
                    min_area_px: int = 3, max_area_px: int = 4000, full_scale: float | None = None) -> Spot | None:
    """The laser spot's sub-pixel centroid, or None when there is no clear spot (never a guess).

    ``image``: grey (uint8, uint16 or float; ``full_scale`` is the value of a saturated pixel,
    by default 255 for uint8 and float, 65535 for uint16; pass 4095 for 12-bit data).
    ``exclude``: boolean mask, True where pixels must be ignored (beacons, reflections).
    ``background``: optional expected image without the spot (same shape, 8-bit DN scale,
    NaN where unknown): a laser-off frame, or :func:`board_background`'s model of the board;
    only pixels where it is finite are searched.

    Reference level: with a background, each pixel's excess is ``image - background``;
    without one it is ``image - white`` with ``white`` the board's white, taken as the 99th
    percentile of the usable pixels. A spot is an 8-connected blob of pixels whose excess is at
    least ``min_peak_dn`` (DN), of ``min_area_px`` to ``max_area_px`` pixels (smaller: a hot
    pixel; larger: a bright area, not a spot). The strongest blob by summed excess is taken;
    if a second one has more than half its summed excess the answer is ambiguous: None.

    Centroid: weights ``w = clip(excess - floor_dn, 0, cap - floor_dn)`` over the pixels within
    ``window_px`` of the blob's centre (recentred twice). ``cap`` is the headroom left under
    full scale by the highest reference level under the spot, less 2 DN, so a saturated pixel
    (whose true excess is unknown but at least the headroom) takes the full weight: a
    saturated plateau counts by its area, and the weight is one and the same function of the
    spot's own brightness at every pixel, whatever the board under it. Without a cap
    (unsaturated spot on a dark background) it is plain intensity weighting above the floor.

    Accuracy: with :func:`board_background` (or a laser-off frame) the centroid is unbiased to
    about 0.02 px on the simulator's renders. Without a background the spot's part over a
    black square falls below the board's white and is lost: where the spot straddles a
    black/white edge the centroid is pulled towards the white side by up to ~2 px (measured).
    Use :func:`locate_spot_on_board` for measurements; the plain call is a detector.

    Confidence (0..1): strength ``min(1, peak excess / (2 min_peak_dn))`` x uniqueness
    ``1 - second / first`` (summed excesses) x roundness ``sqrt(λmin / λmax)`` of the weights'
    second moments.
    """
    f, saturated = _dn8(image, full_scale)
    usable = np.isfinite(f)
    if exclude is not None:
        ex = np.asarray(exclude, dtype=bool)
        if ex.shape != f.shape:
            raise ValueError(f"exclude mask shape {ex.shape} differs from the image's {f.shape}")
        usable &= ~ex
    if background is not None:
        bg = np.asarray(background, dtype=np.float64)
        if bg.shape != f.shape:
            raise ValueError(f"background shape {bg.shape} differs from the image's {f.shape}")
        usable &= np.isfinite(bg)
        if not usable.any():
            return None
        ref = np.where(usable, bg, np.inf)
        reference = "background"
    else:
        if not usable.any():
            return None
        white = float(np.percentile(f[usable], 99.0))
        ref = np.full(f.shape, white)
        reference = "white"
    excess = np.where(usable, f - ref, -np.inf)
    candidates = (excess >= min_peak_dn).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(candidates, connectivity=8)
    if count <= 1:
        return None
    sums = np.bincount(labels.ravel(), weights=np.where(candidates, excess, 0.0).ravel(), minlength=count)
    sums[0] = 0.0
    areas = stats[:, cv2.CC_STAT_AREA]
    sums[areas < min_area_px] = 0.0
    order = np.argsort(sums)[::-1]
    best = int(order[0])
    if sums[best] <= 0.0:
        return None
    if areas[best] > max_area_px:
        return None
    second = float(sums[order[1]]) if count > 2 else 0.0
    if second > 0.5 * sums[best]:
        return None
    blob = labels == best
    ys, xs = np.nonzero(blob)
    e = excess[ys, xs]
    centre = np.array([np.average(xs, weights=e), np.average(ys, weights=e)])
    h, w = f.shape
    for _ in range(3):
        x0, x1 = max(int(math.floor(centre[0] - window_px)), 0), min(int(math.ceil(centre[0] + window_px)) + 1, w)
        y0, y1 = max(int(math.floor(centre[1] - window_px)), 0), min(int(math.ceil(centre[1] + window_px)) + 1, h)
        vv, uu = np.mgrid[y0:y1, x0:x1]
        inside = ((uu - centre[0]) ** 2 + (vv - centre[1]) ** 2 <= window_px ** 2) & usable[y0:y1, x0:x1]
        if not inside.any():
            return None
        r_win = ref[y0:y1, x0:x1]
        headroom = FULL_SCALE_DN - float(np.max(r_win[inside]))
        cap = headroom - 2.0
        if cap <= floor_dn + 2.0:
            return None  # the reference is at full scale: a spot cannot stand above it
        ex_win = excess[y0:y1, x0:x1]
        wgt = np.clip(ex_win - floor_dn, 0.0, cap - floor_dn)
        wgt[saturated[y0:y1, x0:x1]] = cap - floor_dn
        wgt[~inside] = 0.0
        total = wgt.sum()
        if total <= 0:
            return None
        new = np.array([(wgt * uu).sum() / total, (wgt * vv).sum() / total])
        moved = float(np.linalg.norm(new - centre))
        centre = new
        if moved < 1e-3:
            break
    du, dv = uu - centre[0], vv - centre[1]
    cuv = (wgt * du * dv).sum()
    cov = np.array([[(wgt * du * du).sum(), cuv], [cuv, (wgt * dv * dv).sum()]]) / total
    lam = np.linalg.eigvalsh(cov)
    roundness = math.sqrt(max(lam[0], 0.0) / lam[1]) if lam[1] > 0 else 0.0
    peak = float(f[ys, xs].max())
    peak_excess = float(e.max())
    strength = min(1.0, peak_excess / (2.0 * min_peak_dn)) if min_peak_dn > 0 else 1.0
    uniqueness = 1.0 - second / float(sums[best])
    return Spot(u_px=float(centre[0]), v_px=float(centre[1]), peak_dn=peak, excess_dn=peak_excess,
                saturated_px=int((saturated[y0:y1, x0:x1] & (wgt > 0)).sum()), area_px=int((wgt > 0).sum()),
                radius_px=float(math.sqrt(max(lam.sum(), 0.0))), confidence=float(strength * uniqueness * roundness),
                reference=reference)


def without_spot(image: ArrayLike, spot: Spot, radius_px: float = 12.0) -> NDArray:
    """A copy of ``image`` with the spot's disc (``radius_px`` around its centroid) inpainted
    (cv2.inpaint, Telea), for board detection: a saturated spot on or beside a corner can make
    OpenCV's classic chessboard finder miss the board (seen in the simulator). The corners
    inside the disc are then unreliable; :func:`board_pose` leaves them out near the spot.
    Same dtype as the input (uint8 or uint16)."""
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"want a uint8 or uint16 image, got {img.dtype}")
    mask = np.zeros(img.shape[:2], dtype=np.uint8)
    cv2.circle(mask, (int(round(spot.u_px)), int(round(spot.v_px))), int(math.ceil(radius_px)), 1, -1)
    if img.dtype == np.uint8:
        return cv2.inpaint(img, mask, 3.0, cv2.INPAINT_TELEA)
    scaled = cv2.inpaint(np.round(img / 257.0).astype(np.uint8), mask, 3.0, cv2.INPAINT_TELEA)
    out = img.copy()
    out[mask.astype(bool)] = scaled[mask.astype(bool)].astype(np.uint16) * 257
    return out


def board_pose(detection: Detection, K: ArrayLike, dist: ArrayLike, *, exclude_near_px: ArrayLike | None = None,
               exclude_radius_px: float = 25.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The board's pose from a detection: OpenCV's board-to-camera (rvec rad, tvec mm).

    cv2.solvePnP (IPPE, then Levenberg-Marquardt refinement) on the detection's corners with
    the camera's intrinsics ``K`` (3x3) and distortion ``dist`` (k1, k2, p1, p2, k3). Corners
    within ``exclude_radius_px`` of ``exclude_near_px`` (a laser spot, whose light pulls
    cornerSubPix) are left out while at least 6 others remain. ValueError for a rejected
    detection.
    """
    if not detection.ok:
        raise ValueError(f"detection {detection.frame_id!r} is not usable: {detection.reason}")
    obj = np.asarray(detection.object_points, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(detection.image_points, dtype=np.float64).reshape(-1, 2)
    if exclude_near_px is not None:
        keep = np.linalg.norm(img - np.asarray(exclude_near_px, dtype=float).reshape(1, 2), axis=1) > exclude_radius_px
        if keep.sum() >= 6:
            obj, img = obj[keep], img[keep]
    if len(obj) < 4:
        raise ValueError(f"detection {detection.frame_id!r}: {len(obj)} corners, a pose needs at least 4")
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise ValueError(f"detection {detection.frame_id!r}: solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return rvec.ravel(), tvec.ravel()


def _pixels_to_board(uv: NDArray[np.float64], K: NDArray[np.float64], dist: NDArray[np.float64],
                     rvec: NDArray[np.float64], tvec: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Board-plane points (N, 2) mm where the (undistorted) rays of pixels (N, 2) meet Z_w = 0,
    and which hit it in front of the camera."""
    n = cv2.undistortPoints(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2), K, dist,
                            criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
    R = rotvec_to_matrix(rvec)
    origin = -R.T @ np.asarray(tvec, dtype=float)             # camera centre, board frame
    rays = np.column_stack([n, np.ones(len(n))]) @ R            # rows: R^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -origin[2] / rays[:, 2]
    points = origin[None, :2] + lam[:, None] * rays[:, :2]
    return points, np.isfinite(lam) & (lam > 0)


def spot_on_board(spot_px: ArrayLike, detection: Detection, K: ArrayLike, dist: ArrayLike, *,
                  exclude_radius_px: float = 25.0) -> tuple[float, float]:
    """Where a pixel (the spot's centroid, OpenCV convention) lies on the board: (X_w, Y_w) mm.

    The board's pose from the detection (:func:`board_pose`, leaving out corners within
    ``exclude_radius_px`` of the spot), then the pixel's undistorted ray (``K``, ``dist``)
    intersected with the board plane Z_w = 0. ValueError if the ray misses the board plane.
    """
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    uv = np.asarray(spot_px, dtype=np.float64).reshape(1, 2)
    rvec, tvec = board_pose(detection, K, dist, exclude_near_px=uv, exclude_radius_px=exclude_radius_px)
    points, hit = _pixels_to_board(uv, K, dist, rvec, tvec)
    if not hit[0]:
        raise ValueError(f"pixel {uv.ravel().tolist()} does not see the board plane in front of the camera")
    return float(points[0, 0]), float(points[0, 1])


def _checkerboard_white(board: CheckerboardSpec, X: NDArray[np.float64], Y: NDArray[np.float64]) -> NDArray[np.float64]:
    """1 where board point (X, Y) mm is white, 0 where black (DATASET.md's checkerboard frame:
    squares over [-s, cols s) x [-s, rows s), the square diagonal to corner (0, 0) of colour
    ``origin_square``). Outside the squares: the white margin (assumed wide enough)."""
    s = board.square_mm
    cols, rows = board.inner_corners
    inside = (X >= -s) & (X < cols * s) & (Y >= -s) & (Y < rows * s)
    even = (np.floor(X / s) + np.floor(Y / s)) % 2 == 0
    black = even if board.origin_square == "black" else ~even
    return np.where(inside & black, 0.0, 1.0)


def board_background(image: ArrayLike, detection: Detection, board: CheckerboardSpec, K: ArrayLike, dist: ArrayLike,
                     around_px: ArrayLike, *, radius_px: float = 24.0, spot_radius_px: float = 14.0,
                     supersample: int = 6, full_scale: float | None = None) -> NDArray[np.float64]:
    """The board as the camera would see it without the laser, near ``around_px``: an image of
    the same shape, 8-bit DN scale, NaN outside a disc of ``radius_px`` around ``around_px``.

    Model: the board's pose (:func:`board_pose`, leaving out corners near the spot) maps each
    pixel's footprint (``supersample`` x ``supersample`` rays, undistorted) onto the board;
    the fraction F of it that is white is blurred by a Gaussian of sigma s_b and scaled,
    B = black + (white - black) F. The levels and s_b (0..2.5 px) are fitted by least squares
    to the ring ``spot_radius_px`` < r <= ``radius_px`` around the spot, which the spot does
    not reach (the renderer's spot, sigma 3 px, is below 0.01 DN beyond 12 px; for a wider
    spot pass a larger ``spot_radius_px``). If the ring sees one colour only, the contrast is
    taken from the whole board. Checkerboards only (a ChArUco board's markers are not
    modelled: NotImplementedError).
    """
    if isinstance(board, CharucoSpec) or not isinstance(board, CheckerboardSpec):
        raise NotImplementedError("board_background models checkerboards only")
    if not 0 < spot_radius_px < radius_px:
        raise ValueError(f"need 0 < spot_radius_px < radius_px, got {spot_radius_px}, {radius_px}")
    f, saturated = _dn8(image, full_scale)
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    c = np.asarray(around_px, dtype=np.float64).ravel()
    rvec, tvec = board_pose(detection, K, dist, exclude_near_px=c, exclude_radius_px=spot_radius_px + 10.0)
    h, w = f.shape
    pad = 8  # room for the blur
    x0, x1 = int(math.floor(c[0] - radius_px)) - pad, int(math.ceil(c[0] + radius_px)) + pad + 1
    y0, y1 = int(math.floor(c[1] - radius_px)) - pad, int(math.ceil(c[1] + radius_px)) + pad + 1
    vv, uu = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(off, off)
    pu = (uu[..., None, None] + du).ravel()
    pv = (vv[..., None, None] + dv).ravel()
    pts, hit = _pixels_to_board(np.column_stack([pu, pv]), K, dist, rvec, tvec)
    white = np.where(hit, _checkerboard_white(board, pts[:, 0], pts[:, 1]), np.nan)
    F = white.reshape(uu.shape + (supersample * supersample,)).mean(axis=-1)
    if not np.isfinite(F).all():
        raise ValueError("part of the window around the spot does not see the board plane")
    # Pixels of the ring inside the image, unsaturated: what the fit may use.
    r = np.hypot(uu - c[0], vv - c[1])
    in_image = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    sub_f = np.full(uu.shape, np.nan)
    sub_sat = np.ones(uu.shape, dtype=bool)
    iy, ix = np.nonzero(in_image)
    sub_f[iy, ix] = f[vv[iy, ix].astype(int), uu[iy, ix].astype(int)]
    sub_sat[iy, ix] = saturated[vv[iy, ix].astype(int), uu[iy, ix].astype(int)]
    ring = in_image & (r > spot_radius_px) & (r <= radius_px) & ~sub_sat & np.isfinite(sub_f)
    if ring.sum() < 20:
        raise ValueError("too few pixels around the spot to model the board's background")
    target = sub_f[ring]
    if np.ptp(F[ring]) > 0.3:
        best = None
        for sigma in np.arange(0.0, 2.51, 0.1):
            Fb = F if sigma == 0 else cv2.GaussianBlur(F, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
            A = np.column_stack([np.ones(int(ring.sum())), Fb[ring]])
            coef = np.linalg.lstsq(A, target, rcond=None)[0]
            res = float(np.mean((A @ coef - target) ** 2))
            if best is None or res < best[0]:
                best = (res, Fb, coef)
    else:
        # One colour in the ring: its level from the ring, the contrast from the whole board.
        mask = np.zeros(f.shape, dtype=np.uint8)
        hull = cv2.convexHull(np.asarray(detection.image_points, dtype=np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
        dark, bright = np.percentile(f[mask.astype(bool)], [10, 90])
        Fb = cv2.GaussianBlur(F, (0, 0), 0.8, borderType=cv2.BORDER_REPLICATE)
        contrast = float(bright - dark)
        coef = np.array([float(np.median(target)) - contrast * float(np.mean(F[ring])), contrast])
        best = (0.0, Fb, coef)
    _, Fb, coef = best
    model = coef[0] + coef[1] * Fb
    out = np.full(f.shape, np.nan)
    keep = in_image & (r <= radius_px)
    iy, ix = np.nonzero(keep)
    out[vv[iy, ix].astype(int), uu[iy, ix].astype(int)] = model[iy, ix]
    return out


def locate_spot_on_board(image: ArrayLike, detection: Detection, board: CheckerboardSpec, K: ArrayLike,
                         dist: ArrayLike, *, exclude: ArrayLike | None = None, min_peak_dn: float = 20.0,
                         spot_radius_px: float = 14.0, full_scale: float | None = None
                         ) -> tuple[Spot, tuple[float, float]] | None:
    """The laser spot measured on the board: (its Spot, (X_w, Y_w) mm), or None without a spot.

    :func:`find_laser_spot` against the board's white finds the spot; :func:`board_background`
    models the board under and around it; :func:`find_laser_spot` against that model measures
    it (once more if it moved by over 2 px); :func:`spot_on_board` maps it onto the board.
    """
    coarse = find_laser_spot(image, exclude=exclude, min_peak_dn=min_peak_dn, full_scale=full_scale)
    if coarse is None:
        return None
    centre = coarse.uv
    fine = None
    for _ in range(2):
        bg = board_background(image, detection, board, K, dist, centre, spot_radius_px=spot_radius_px,
                              radius_px=spot_radius_px + 10.0, full_scale=full_scale)
        fine = find_laser_spot(image, exclude=exclude, background=bg, min_peak_dn=min_peak_dn,
                               window_px=spot_radius_px, full_scale=full_scale)
        if fine is None:
            return None
        if np.linalg.norm(fine.uv - centre) < 2.0:
            break
        centre = fine.uv
    assert fine is not None
    return fine, spot_on_board(fine.uv, detection, K, dist)


MIN_TRACE_POINTS = 3
MIN_TRACE_SPAN_MM = 5.0


@dataclass(frozen=True)
class Trace:
    """A straight-line fit to the laser spot's positions on the board (board frame, mm).

    ``angle_deg``: the angle from the board's Y_w grid lines to the trace, positive towards
    +X_w (atan2(dX, dY)), folded into (-90, 90]; ``direction_w`` = (sin a, cos a) is the unit
    direction of that angle; ``angle_sigma_deg``: its 1σ from the scatter about the line
    (N - 2 degrees of freedom: crude with 3 points).
    ``rms_mm``: RMS distance of the points from the line. ``along_mm``/``across_mm``: each
    point's coordinate along ``direction_w`` from the centroid and its offset from the line
    towards the normal (cos a, -sin a) (the +X_w side). ``curvature_per_mm``: second
    derivative of the offset along the line, from a parabola fit (4 points or more; its σ,
    ``curvature_sigma_per_mm``, from the fit's residuals needs 5 or more). With the aux readings,
    ``aux_rate_mm``: the spot's travel along ``direction_w`` per unit tan(aux), mm (-H for a
    board at distance H above the aux axis with X_t along +X_w), and ``board_distance_mm`` =
    |aux_rate_mm|.
    """

    angle_deg: float
    angle_sigma_deg: float | None
    rms_mm: float
    n_points: int
    span_mm: float
    centroid_w: tuple[float, float]
    direction_w: tuple[float, float]
    along_mm: tuple[float, ...]
    across_mm: tuple[float, ...]
    curvature_per_mm: float | None = None
    curvature_sigma_per_mm: float | None = None
    aux_deg: tuple[float, ...] | None = None
    aux_rate_mm: float | None = None
    board_distance_mm: float | None = None


def fit_trace(points_w: ArrayLike, aux_deg: Sequence[float] | None = None, *,
              point_sigma_mm: float | None = None) -> Trace:
    """Total-least-squares line through the spot positions of an aux sweep (board frame, mm).

    ``points_w``: (N, 2) (X_w, Y_w) mm, or (N, 3) with Z_w ignored. ``aux_deg``: optional aux
    readings of the points (degrees), for the board's distance from the aux axis (see
    :class:`Trace`). The line is through the centroid along the principal direction; the
    angle, residuals and curvature are as :class:`Trace` describes. ``point_sigma_mm``: the
    spot positions' 1σ if known (about 0.006 mm with :func:`locate_spot_on_board` on the
    simulator's camera Z): the σ's then use the larger of it and the scatter's own estimate,
    which a handful of points (2 degrees of freedom for the curvature from 5) gives only
    roughly. ValueError with fewer than 3 points, non-finite values, or a span along the line
    under 5 mm.
    """
    p = np.asarray(points_w, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"want (N, 2) board points, got shape {p.shape}")
    p = p[:, :2]
    if len(p) < MIN_TRACE_POINTS:
        raise ValueError(f"a trace needs at least {MIN_TRACE_POINTS} points, got {len(p)}")
    if not np.isfinite(p).all():
        raise ValueError("trace points must be finite")
    centroid = p.mean(axis=0)
    q = p - centroid
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    d = vt[0]
    angle = math.degrees(math.atan2(d[0], d[1]))
    angle = (angle + 90.0) % 180.0 - 90.0
    if angle <= -90.0:
        angle += 180.0
    a = math.radians(angle)
    d = np.array([math.sin(a), math.cos(a)])
    n = np.array([math.cos(a), -math.sin(a)])
    v, e = q @ d, q @ n
    span = float(v.max() - v.min())
    if span < MIN_TRACE_SPAN_MM:
        raise ValueError(f"the trace spans {span:.2f} mm; at least {MIN_TRACE_SPAN_MM} mm are needed for an angle")
    N = len(p)
    rms = float(np.sqrt(np.mean(e ** 2)))
    svv = float(np.sum(v ** 2))
    sigma_e = math.sqrt(float(np.sum(e ** 2)) / (N - 2))
    floor = 0.0 if point_sigma_mm is None else float(point_sigma_mm)
    sigma_e = max(sigma_e, floor)
    angle_sigma = math.degrees(sigma_e / math.sqrt(svv))
    curvature = curvature_sigma = None
    if N >= 4:
        A = np.column_stack([np.ones(N), v, v ** 2])
        coef, *_ = np.linalg.lstsq(A, e, rcond=None)
        curvature = float(2.0 * coef[2])
        if N >= 5:
            res = e - A @ coef
            s2 = max(float(np.sum(res ** 2)) / (N - 3), floor ** 2)
            cov = s2 * np.linalg.inv(A.T @ A)
            curvature_sigma = float(2.0 * math.sqrt(cov[2, 2]))
    aux_t = aux_rate = distance = None
    if aux_deg is not None:
        aux = np.asarray(aux_deg, dtype=np.float64).ravel()
        if aux.shape != (N,) or not np.isfinite(aux).all():
            raise ValueError(f"aux_deg must hold {N} finite readings, got {aux.shape}")
        if np.ptp(aux) <= 0:
            raise ValueError("aux_deg must vary over the sweep")
        w = np.radians(aux)
        # Spot travel along the trace: v = v0 + rate tan(aux) + k (sec(aux) - 1) (see laser_guidance).
        basis = [np.ones(N), np.tan(w)]
        if N >= 4:
            basis.append(1.0 / np.cos(w) - 1.0)
        coef = np.linalg.lstsq(np.column_stack(basis), v, rcond=None)[0]
        aux_t, aux_rate, distance = tuple(float(x) for x in aux), float(coef[1]), float(abs(coef[1]))
    return Trace(angle_deg=float(angle), angle_sigma_deg=float(angle_sigma), rms_mm=rms, n_points=N, span_mm=span,
                 centroid_w=(float(centroid[0]), float(centroid[1])), direction_w=(float(d[0]), float(d[1])),
                 along_mm=tuple(float(x) for x in v), across_mm=tuple(float(x) for x in e),
                 curvature_per_mm=curvature, curvature_sigma_per_mm=curvature_sigma,
                 aux_deg=aux_t, aux_rate_mm=aux_rate, board_distance_mm=distance)


MIN_LASER_TILT_DEG = 0.01
"""A laser lean below this is never called significant, whatever its σ."""


@dataclass(frozen=True)
class LaserGuidance:
    """What a laser trace says about the board's yaw and the laser (see :func:`laser_guidance`).

    ``trace_angle_deg``: the trace's angle to the Y_w grid lines, the combined figure
    ψ + atan(m ȳ / H). ``turn_about_z_deg``: turn the board by this about its own Z_w axis
    (``Lab.turn_board((0, 0, turn), about="board")``) to align the trace with the grid lines
    (paper A.3 step 2). ``laser_m`` (and 1σ, from the trace's curvature; None without
    curvature or H): the beam's x slope m in the body frame at main 0 (direction (m, n, 1));
    ``laser_tilt_deg`` = atan(m), its lean towards +X_b about Y_b; ``laser_m_significant``:
    |m| > 3σ. ``spot_offset_mm`` ȳ: the trace's centroid's distance along it from the aux
    axis (given ``aux_axis_w``); ``yaw_deg`` (and 1σ) the board's yaw ψ with the laser's share
    removed, and ``turn_for_yaw_deg`` = -yaw_deg the turn that zeroes ψ itself (given ȳ and m).
    """

    trace_angle_deg: float
    tolerance_deg: float
    within_tolerance: bool
    turn_about_z_deg: float
    instructions: tuple[str, ...]
    board_distance_mm: float | None = None
    laser_m: float | None = None
    laser_m_sigma: float | None = None
    laser_tilt_deg: float | None = None
    laser_tilt_sigma_deg: float | None = None
    laser_m_significant: bool | None = None
    spot_offset_mm: float | None = None
    yaw_deg: float | None = None
    yaw_sigma_deg: float | None = None
    turn_for_yaw_deg: float | None = None

    @property
    def instruction(self) -> str:
        return "; ".join(self.instructions)


def laser_guidance(trace: Trace, tolerance_deg: float, *, board_distance_mm: float | None = None,
                   aux_axis_w: ArrayLike | None = None) -> LaserGuidance:
    """Yaw guidance from a laser trace (paper A.3 step 2), and what the trace says about m.

    ``trace``: :func:`fit_trace` of an aux sweep at main 0 (with its aux readings for H and the
    sweep's sense). ``board_distance_mm``: H, the board plane's distance from the aux axis, mm,
    overriding the sweep's; without aux readings the trace is taken to run along +Y_t (X_t
    along +X_w, |ψ| < 90°). ``aux_axis_w``: see below.

    The laser sits on the platform; at main 0 its beam has the direction (m, n, 1) in body =
    turntable axes (the paper's), and an aux sweep turns it about X_t. **What the trace can
    tell.** The beam sweeps a hyperboloid about X_t; the board plane (level, a distance H above
    the aux axis) cuts it in a hyperbola whose axis is X_t. In turntable coordinates, at the
    spot's distance y from the point above the aux axis (along Y_t), the trace's local slope is
    dx/dy = m y / H (exact at y = 0, first order elsewhere); so, with the board at yaw ψ
    (C_t^w = R3(ψ), a trace parallel to Y_t is at ψ to the Y_w lines):

    * **first order**, the trace is a straight line at ``ψ + atan(m ȳ / H)``, ȳ the spot's mean
      offset from above the aux axis over the sweep (about the laser's lateral offset from
      that axis, plus n H). From the line alone ψ and m cannot be told apart: a laser leaning
      by m and a board turned by m ȳ / H give the same line. Aligning the trace with the grid
      (``turn_about_z_deg``, what the paper does) leaves ψ = -atan(m ȳ / H): 0.044° per degree
      of laser lean with the simulator's laser 30 mm off the axis at H = 685 mm. It is exact
      for m = 0 (the beam then sweeps a plane normal to X_t, whose cut with any board plane is
      a straight line normal to X_t: at exactly ψ to the grid on a level board), and to first
      order when the sweep is centred on the spot passing over the aux axis (ȳ = 0).
    * **second order**, the curvature of the trace is m / H: m = curvature x H, with H the
      board's distance from the aux axis (``board_distance_mm``, or from the sweep when the
      trace was fitted with its aux readings: the spot travels H tan(aux)). It is weak: over a
      sweep of ±4° (±48 mm) the sag is 1.7 mm x m, 0.03 mm per degree of lean; the σ comes
      from the fit's residuals (5 points or more; see :func:`fit_trace`'s
      ``point_sigma_mm``). Measured on the simulator (camera Z, 5 frames over ±4°, spots good
      to 0.005 mm): m to 0.0025 RMS (0.14° of lean) over 8 seeds, so a lean of about half a
      degree or more is detected.
    * ȳ needs the aux axis's place on the board, which the trace does not give to useful
      accuracy (only through the second-order travel of the spot, which n confounds).
      ``aux_axis_w``: (X_w, Y_w) mm of any point of the aux axis projected along Z_w onto
      the board: r_wt^w's first two components from a previous calibration or the nominal
      station, or :func:`aux_axis_on_board` from the sweep's own camera poses. With it and m,
      ``yaw_deg`` = trace angle - atan(m ȳ / H) separates ψ; a few mm of error in the axis give
      m x (error / H) of yaw error. The separation carries m's noise times ȳ / H (0.006° RMS
      measured, against 0.003° for the trace angle itself), so it pays only when the lean is
      significant: the instruction offers ``turn_for_yaw_deg`` then, and otherwise the plain
      alignment, ``turn_about_z_deg``.

    ``tolerance_deg`` applies to the trace angle (``within_tolerance``). The instruction's
    sense: a positive turn about +Z_w (up, the board's back) is counter-clockwise seen from
    above, clockwise seen from the turntable. ``Lab.turn_board((0, 0, θ), about="board")``
    changes ψ by +θ, so the turn is minus the angle.
    """
    if not tolerance_deg > 0:
        raise ValueError(f"tolerance_deg must be > 0, got {tolerance_deg}")
    angle = trace.angle_deg
    turn = -angle
    within = abs(angle) <= tolerance_deg
    sense = "counter-clockwise" if turn > 0 else "clockwise"
    lines: list[str] = []
    if within:
        lines.append(f"aligned: the laser trace is {angle:+.3f}° off the board's Y grid lines "
                     f"(tolerance {tolerance_deg:g}°)")
    else:
        lines.append(f"turn the board about its Z axis by {turn:+.3f}° ({sense} seen from above) "
                     f"until the laser trace runs along the board's Y grid lines (now {angle:+.3f}° off)")
    # Board distance from the aux axis: given, or from the sweep. The sign of the sweep rate says
    # whether the trace's direction (towards +Y_w) runs along +Y_t (rate < 0) or -Y_t.
    if board_distance_mm is not None:
        if not board_distance_mm > 0:
            raise ValueError(f"board_distance_mm must be > 0, got {board_distance_mm}")
        H, orientation = float(board_distance_mm), -1.0 if (trace.aux_rate_mm or -1.0) < 0 else 1.0
    elif trace.aux_rate_mm is not None:
        H, orientation = abs(trace.aux_rate_mm), -1.0 if trace.aux_rate_mm < 0 else 1.0
    else:
        H, orientation = None, -1.0
    m = m_sigma = tilt = tilt_sigma = significant = None
    if H is not None and trace.curvature_per_mm is not None:
        # Curvature of the offset towards the +X_w normal; X_t is +X_w when Y_t runs along the trace.
        m = -orientation * trace.curvature_per_mm * H
        tilt = math.degrees(math.atan(m))
        if trace.curvature_sigma_per_mm is not None:
            m_sigma = trace.curvature_sigma_per_mm * H
            tilt_sigma = math.degrees(m_sigma / (1.0 + m * m))
            significant = abs(m) > 3.0 * m_sigma and abs(tilt) >= MIN_LASER_TILT_DEG
    offset = yaw = yaw_sigma = turn_yaw = None
    if aux_axis_w is not None:
        axis = np.asarray(aux_axis_w, dtype=np.float64).ravel()[:2]
        offset = float((np.asarray(trace.centroid_w) - axis) @ np.asarray(trace.direction_w)) * -orientation
        if m is not None and H is not None:
            share = math.degrees(math.atan(m * offset / H))
            yaw = angle - share
            if m_sigma is not None:
                yaw_sigma = math.hypot(math.degrees(m_sigma * abs(offset) / H), trace.angle_sigma_deg or 0.0)
            turn_yaw = -yaw
    if m is not None:
        if significant:
            lines.append(f"the laser leans by {tilt:+.2f}° ± {tilt_sigma:.2f}° about the body's Y axis "
                         f"(m = {m:+.4f}): turn it by {-tilt:+.2f}° about Y_b, or aligning the trace leaves "
                         "the board's yaw off by the laser's share")
        elif m_sigma is not None:
            lines.append(f"laser lean about Y_b {tilt:+.2f}° ± {tilt_sigma:.2f}°: not significant")
    if yaw is not None and significant:
        lines.append(f"board yaw with the laser's share ({angle - yaw:+.4f}°) removed: {yaw:+.4f}°; "
                     f"turning by {turn_yaw:+.4f}° zeroes it")
    return LaserGuidance(trace_angle_deg=angle, tolerance_deg=float(tolerance_deg), within_tolerance=within,
                         turn_about_z_deg=turn, instructions=tuple(lines), board_distance_mm=H, laser_m=m,
                         laser_m_sigma=m_sigma, laser_tilt_deg=tilt, laser_tilt_sigma_deg=tilt_sigma,
                         laser_m_significant=significant, spot_offset_mm=offset, yaw_deg=yaw,
                         yaw_sigma_deg=yaw_sigma, turn_for_yaw_deg=turn_yaw)


def aux_axis_on_board(camera_centres_w: ArrayLike, aux_deg: Sequence[float], trace: Trace) -> tuple[float, float]:
    """A point of the aux axis projected along Z_w onto the board, (X_w, Y_w) mm, from a sweep's
    camera poses: the camera rides on the platform, so its centre r_wk^w(aux) (from
    :func:`board_pose`: r = -R^T t) circles the aux axis.

    Fit r(ω) = p + q sin ω + s (cos ω - 1) per coordinate; then r(0) = p and, with u the aux
    axis's direction on the board (normal to the trace, ``trace.direction_w`` turned by -90°:
    X_t), q = u x (r(0) - a): the axis point is a = p - q x u (up to a shift along u). This
    uses the camera's first-order motion only, so it is good to about σ_position / sweep
    (radians): a fraction of a mm over ±4°.
    """
    r = np.asarray(camera_centres_w, dtype=np.float64).reshape(-1, 3)
    w = np.radians(np.asarray(aux_deg, dtype=np.float64).ravel())
    if len(r) != len(w) or len(r) < 3:
        raise ValueError("need at least 3 camera centres with their aux readings")
    A = np.column_stack([np.ones(len(w)), np.sin(w), np.cos(w) - 1.0])
    coef = np.linalg.lstsq(A, r, rcond=None)[0]
    p, q = coef[0], coef[1]
    d = np.asarray(trace.direction_w, dtype=float)
    u = np.array([d[1], -d[0], 0.0])
    orientation = -1.0 if (trace.aux_rate_mm or -1.0) < 0 else 1.0
    u = -orientation * u
    a = p - np.cross(q, u)
    return float(a[0]), float(a[1])


# =============================================================================================
# 3. Free-frame coverage (ROS camera_calibration)
# =============================================================================================

PARAM_NAMES = ("x", "y", "size", "skew")
ROS_TARGET_SPANS = (0.7, 0.7, 0.4, 0.5)
"""ROS camera_calibration's param_ranges: the span each parameter must cover."""
ROS_ENOUGH_SAMPLES = 40
"""ROS: with this many accepted samples the coverage is good enough whatever the spans."""


@dataclass(frozen=True)
class FrameParams:
    """ROS camera_calibration's view parameters of one detection, each in [0, 1].

    ``x``, ``y``: the corners' mean in the image, normalised after shrinking the image by half
    the board's apparent size all round (ROS: (mean - √area / 2) / (width - √area), clipped);
    ``size``: √(area of the outer corners' quadrilateral / image area); ``skew``:
    min(1, 2 |π/2 - angle at the top-right outer corner|) in radians, 0 = square-on.
    """

    x: float
    y: float
    size: float
    skew: float

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y, self.size, self.skew])


def _outer_corners(detection: Detection) -> NDArray[np.float64]:
    """The board's four outer inner corners in the image, ROS order: up-left (first corner), up-right,
    down-right, down-left. From the ids when all four were detected, else through a homography
    of the detected corners (ChArUco boards seen in part)."""
    obj = np.asarray(detection.object_points, dtype=np.float64)[:, :2]
    img = np.asarray(detection.image_points, dtype=np.float64)
    lo, hi = obj.min(axis=0), obj.max(axis=0)
    targets = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    out = np.empty((4, 2))
    missing = []
    for k, t in enumerate(targets):
        hit = np.nonzero(np.all(np.isclose(obj, t, atol=1e-6), axis=1))[0]
        if hit.size:
            out[k] = img[hit[0]]
        else:
            missing.append(k)
    if missing:
        if len(obj) < 4:
            raise ValueError("too few corners for the board's outline")
        H, _ = cv2.findHomography(obj, img, 0)
        if H is None:
            raise ValueError("cannot map the board's outline into the image")
        proj = cv2.perspectiveTransform(targets[missing].reshape(-1, 1, 2), H).reshape(-1, 2)
        out[missing] = proj
    return out


def frame_parameters(detection: Detection, image_size: tuple[int, int]) -> FrameParams:
    """ROS camera_calibration's (x, y, size, skew) of a detection in an image of (width, height) px.

    As ROS's ``get_parameters``: outer corners (first corner, end of the first row, last
    corner, start of the last row); area of their quadrilateral (half the cross product of
    its diagonals); skew from the angle at the second (top-right) corner. The corners' order
    follows the board frame (ids), not the image, as in ROS. ValueError for a rejected detection.
    """
    if not detection.ok:
        raise ValueError(f"detection {detection.frame_id!r} is not usable: {detection.reason}")
    width, height = image_size
    img = np.asarray(detection.image_points, dtype=np.float64)
    up_left, up_right, down_right, down_left = _outer_corners(detection)
    a, b, c = up_right - up_left, down_right - up_right, down_left - down_right
    p, q = b + c, a + b
    area = abs(p[0] * q[1] - p[1] * q[0]) / 2.0
    ab, cb = up_left - up_right, down_right - up_right
    cosang = float(np.dot(ab, cb) / (np.linalg.norm(ab) * np.linalg.norm(cb)))
    angle = math.acos(max(-1.0, min(1.0, cosang)))
    skew = min(1.0, 2.0 * abs(math.pi / 2.0 - angle))
    border = math.sqrt(area)
    px = min(1.0, max(0.0, (float(img[:, 0].mean()) - border / 2.0) / (width - border)))
    py = min(1.0, max(0.0, (float(img[:, 1].mean()) - border / 2.0) / (height - border)))
    size = math.sqrt(area / (width * height))
    return FrameParams(px, py, min(1.0, size), skew)


def param_distance(a: FrameParams, b: FrameParams) -> float:
    """ROS's distance between two samples: the L1 norm of the parameter difference."""
    return float(np.abs(a.as_array() - b.as_array()).sum())


def is_novel(params: FrameParams, previous: Sequence[FrameParams], min_distance: float = 0.2) -> bool:
    """True when ``params`` lies farther than ``min_distance`` (L1, as ROS: a sample within 0.2 of
    one already taken is refused) from every previous sample, or there is none."""
    return all(param_distance(params, p) > min_distance for p in previous)


def is_still(prev_corners: ArrayLike | None, corners: ArrayLike, max_motion_px: float = 0.5) -> bool:
    """True when the board stopped: the mean displacement (px) of corresponding corners between two
    consecutive frames is at most ``max_motion_px`` (ROS's is_slow_moving). False without a
    previous frame or when the corner sets differ in size."""
    if prev_corners is None:
        return False
    a = np.asarray(prev_corners, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if a.shape != b.shape or len(a) == 0:
        return False
    return float(np.mean(np.linalg.norm(b - a, axis=1))) <= max_motion_px


@dataclass
class Coverage:
    """Accepted free frames of one camera and how well they cover the views (ROS's compute_goodenough).

    ``image_size`` (width, height) px. Per parameter, the range over the samples, with the
    lower end of size and skew pinned at 0 as in ROS (small or square-on views earn nothing);
    progress = min(1, span / target span) with ROS's targets (0.7, 0.7, 0.4, 0.5);
    ``good_enough`` when every progress is 1 or ``enough_samples`` (ROS: 40) frames were taken.
    ``occupancy``: a grid (rows, columns) over the image counting the accepted frames whose
    corners fell in each cell (a frame counts once per cell), for the UI's coverage map.
    """

    image_size: tuple[int, int]
    grid: tuple[int, int] = (8, 8)
    target_spans: tuple[float, float, float, float] = ROS_TARGET_SPANS
    enough_samples: int = ROS_ENOUGH_SAMPLES
    samples: list[FrameParams] = field(default_factory=list)
    occupancy: NDArray[np.int64] = field(init=False)

    def __post_init__(self) -> None:
        self.occupancy = np.zeros(self.grid, dtype=np.int64)

    def offer(self, detection: Detection, prev_corners: ArrayLike | None = None, *, min_distance: float = 0.2,
              max_motion_px: float | None = 0.5) -> tuple[bool, str]:
        """Accept a detection if it is new enough (and, with ``max_motion_px``, still): (accepted, why)."""
        if not detection.ok:
            return False, f"no usable board: {detection.reason}"
        params = frame_parameters(detection, self.image_size)
        if not is_novel(params, self.samples, min_distance):
            return False, "too similar to a frame already taken: move or tilt the board"
        if max_motion_px is not None and not is_still(prev_corners, detection.image_points, max_motion_px):
            return False, "the board is moving: hold it still"
        self.add(params, detection.image_points)
        return True, "accepted"

    def add(self, params: FrameParams, corners: ArrayLike | None = None) -> None:
        """Record an accepted frame: its parameters and (for the map) its corners (N, 2) px."""
        self.samples.append(params)
        if corners is None:
            return
        uv = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        width, height = self.image_size
        rows, cols = self.grid
        c = np.clip(np.floor((uv[:, 0] + 0.5) / width * cols), 0, cols - 1).astype(int)
        r = np.clip(np.floor((uv[:, 1] + 0.5) / height * rows), 0, rows - 1).astype(int)
        hit = np.zeros(self.grid, dtype=bool)
        hit[r, c] = True
        self.occupancy += hit

    @property
    def ranges(self) -> list[tuple[float, float]]:
        """Per parameter (x, y, size, skew): (low, high) over the samples; size and skew low = 0."""
        if not self.samples:
            return [(0.0, 0.0)] * 4
        arr = np.array([s.as_array() for s in self.samples])
        lo, hi = arr.min(axis=0), arr.max(axis=0)
        lo[2] = lo[3] = 0.0
        return [(float(a), float(b)) for a, b in zip(lo, hi)]

    @property
    def progress(self) -> dict[str, float]:
        """Per parameter, 0..1: min(1, span / target span)."""
        return {name: min(1.0, (hi - lo) / target)
                for name, (lo, hi), target in zip(PARAM_NAMES, self.ranges, self.target_spans)}

    @property
    def good_enough(self) -> bool:
        if not self.samples:
            return False
        return len(self.samples) >= self.enough_samples or all(p >= 1.0 for p in self.progress.values())

    @property
    def coverage_map(self) -> NDArray[np.bool_]:
        """Which grid cells any accepted frame's corners fell in."""
        return self.occupancy > 0

    @property
    def covered_fraction(self) -> float:
        return float(self.coverage_map.mean())


# =============================================================================================
# 4. Verification: reprojection on held-back turntable frames
# =============================================================================================

def _mount_height(result: ResultDocument, C_t_w: NDArray[np.float64], r_wt_w: NDArray[np.float64]) -> float:
    """h from the result's gauge: mount_height_mm, else its derived_mount_height_mm, else derived
    from body_origin_world_z_mm as the solver does (b_z = r_wt^w_z + (C_t^w)_33 h)."""
    gauge = result.gauge
    if gauge.mount_height_mm is not None:
        return float(gauge.mount_height_mm)
    extra = gauge.model_extra or {}
    if extra.get("derived_mount_height_mm") is not None:
        return float(extra["derived_mount_height_mm"])
    if gauge.body_origin_world_z_mm is not None:
        return float((gauge.body_origin_world_z_mm - r_wt_w[2]) / C_t_w[2, 2])
    raise ValueError("the result's gauge holds no mount height")


def reprojection_errors(result: ResultDocument, observations: Sequence[FrameObservation],
                        readings_deg: Mapping[str, tuple[float, float]], *,
                        kinematics: Kinematics | str | None = None) -> dict[str, float]:
    """RMS reprojection error (px, per coordinate: sqrt(Σ|Δ|² / 2N), the solver's per-frame
    convention) of each turntable frame in ``readings_deg`` {frame_id: (main, aux) degrees},
    re-predicted from a calibration ``result`` alone (:func:`residual_vectors`). Frames held
    back from the solve test the result honestly."""
    vectors = residual_vectors(result, observations, readings_deg, kinematics=kinematics)
    return {fid: float(np.sqrt(np.sum(d ** 2) / (2 * len(d)))) for fid, d in vectors.items()}


def residual_vectors(result: ResultDocument, observations: Sequence[FrameObservation],
                     readings_deg: Mapping[str, tuple[float, float]], *,
                     kinematics: Kinematics | str | None = None) -> dict[str, NDArray[np.float64]]:
    """Predicted minus observed corner positions (N, 2) px of each turntable frame in
    ``readings_deg`` {frame_id: (main, aux) degrees}, predicted from a calibration ``result``
    alone, in the order of the frame's observed corners.

    For frame i of camera k: C_b^t from the readings and the turntable kinematics
    (``kinematics``, else the result's ``turntable.kinematics`` if it carries one, else the
    default outer-aux-x; with the result's ``turntable.axis_nonorthogonality_deg`` if any),
    then C_k^w = C_t^w C_b^t C_k^b and r_wk^w = r_wt^w + C_t^w C_b^t ((0, 0, h) + r_bk^b)
    (CONVENTIONS.md), h from the gauge (:func:`_mount_height`); the board corners are
    projected with the camera's intrinsics and distortion (cv2.projectPoints).
    ValueError for a frame id without observations or a camera the result does not hold.
    """
    tt = result.turntable
    C_t_w = np.asarray(tt.rotation_tt_to_world, dtype=np.float64)
    r_wt_w = np.asarray(tt.origin_in_world_mm, dtype=np.float64)
    h = _mount_height(result, C_t_w, r_wt_w)
    extra = tt.model_extra or {}
    kin = Kinematics(kinematics if kinematics is not None else extra.get("kinematics", Kinematics.OUTER_AUX_X))
    eps = float(extra.get("axis_nonorthogonality_deg", 0.0) or 0.0)
    by_id = {o.frame_id: o for o in observations}
    vectors: dict[str, NDArray[np.float64]] = {}
    for frame_id, reading in readings_deg.items():
        obs = by_id.get(frame_id)
        if obs is None:
            raise ValueError(f"frame {frame_id!r}: no observation")
        cam = result.cameras.get(obs.camera_id)
        if cam is None:
            raise ValueError(f"frame {frame_id!r}: camera {obs.camera_id!r} is not in the result")
        main, aux = (float(x) for x in reading)
        C_k_w, r_wk_w = camera_pose_in_world(C_t_w, r_wt_w, C_b_t(main, aux, kin, eps), h,
                                             np.asarray(cam.rotation_cam_to_body, dtype=np.float64),
                                             np.asarray(cam.position_in_body_mm, dtype=np.float64))
        rvec, tvec = pose_to_rvec_tvec(C_k_w, r_wk_w)
        uv, _ = cv2.projectPoints(np.asarray(obs.object_points, dtype=np.float64).reshape(-1, 3), rvec, tvec,
                                  cam.intrinsics.camera_matrix(), cam.intrinsics.dist_coeffs())
        vectors[frame_id] = uv.reshape(-1, 2) - np.asarray(obs.image_points, dtype=np.float64).reshape(-1, 2)
    return vectors
