"""Capture planning: turntable readings at which a camera sees the whole fixed board.

Pure geometry on a station's nominal numbers (the simulator's truth, or the station file
of a real station). For each camera the planner finds the readings (main, aux) that face
the board best, then sweeps each axis alone from there, as the paper's Section 4.2 does:
rotations about Z_t, about X_t, and the ones that bring cameras X and Y to the board.
Axis-pure sweeps are what the paper's chain (Appendix A) needs; the joint solver takes any.
Angles in degrees, lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from solver.camera import PinholeCamera
from solver.frames import C_b_t, Kinematics, Mat3, Vec3, camera_pose_in_world


@dataclass(frozen=True)
class MountedCamera:
    """A camera and its installation in the body: C_k^b and r_bk^b (mm)."""

    camera: PinholeCamera
    C_k_b: Mat3
    r_bk_b: Vec3


@dataclass(frozen=True)
class StationGeometry:
    """What the planner needs to know of a station, nominal values."""

    cameras: dict[str, MountedCamera]
    C_t_w: Mat3
    r_wt_w: Vec3
    mount_height_mm: float
    board_outline_w: NDArray[np.float64]
    """Points (N, 3) in the board frame that must all be in view (the board's outer corners)."""
    kinematics: Kinematics = Kinematics.OUTER_AUX_X
    main_limits_deg: tuple[float, float] = (-360.0, 360.0)
    aux_limits_deg: tuple[float, float] = (-95.0, 95.0)

    def camera_pose(self, camera_id: str, main_deg: float, aux_deg: float) -> tuple[Mat3, Vec3]:
        """(C_k^w, r_wk^w) of camera ``camera_id`` at the given readings."""
        mounted = self.cameras[camera_id]
        return camera_pose_in_world(
            self.C_t_w, self.r_wt_w, C_b_t(main_deg, aux_deg, self.kinematics),
            self.mount_height_mm, mounted.C_k_b, mounted.r_bk_b,
        )


@dataclass(frozen=True)
class BoardView:
    """How camera k sees the board at one pose."""

    visible: bool
    """Every outline point in front of the camera and inside the sensor with the margin."""
    margin_px: float
    """Smallest distance of an outline point to the sensor edge (negative: outside)."""
    obliquity_deg: float
    """Angle between the optic axis and the board normal pointing at the camera."""
    area_fraction: float
    """Share of the sensor that the board's outline covers."""


def board_view(geometry: StationGeometry, camera_id: str, main_deg: float, aux_deg: float,
               margin_px: float = 40.0, max_obliquity_deg: float = 60.0) -> BoardView:
    """Evaluate camera ``camera_id``'s view of the board at readings (main, aux)."""
    cam = geometry.cameras[camera_id].camera
    C_k_w, r_wk_w = geometry.camera_pose(camera_id, main_deg, aux_deg)
    uv, in_front = cam.project_world(geometry.board_outline_w, C_k_w, r_wk_w)
    # The camera sits on the -Z_w side; the board normal towards it is -Z_w, in camera axes:
    normal_cam = C_k_w.T @ np.array([0.0, 0.0, -1.0])
    obliquity = float(np.degrees(np.arccos(np.clip(-normal_cam[2], -1.0, 1.0))))
    if not in_front.all() or r_wk_w[2] >= 0:
        return BoardView(False, -np.inf, obliquity, 0.0)
    edge = np.minimum.reduce([uv[:, 0] + 0.5, cam.width - 0.5 - uv[:, 0], uv[:, 1] + 0.5, cam.height - 0.5 - uv[:, 1]])
    margin = float(edge.min())
    area = cv2.contourArea(cv2.convexHull(uv.astype(np.float32))) / (cam.width * cam.height)
    visible = margin >= margin_px and obliquity <= max_obliquity_deg
    return BoardView(visible, margin, obliquity, float(area))


def _rotations(axis: int, angles_deg: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (n, 3, 3) about x (0) or z (2) by ``angles_deg``, as solver/frames.py's Rx, Rz."""
    c, s = np.cos(np.radians(angles_deg)), np.sin(np.radians(angles_deg))
    R = np.zeros((len(c), 3, 3))
    i, j = (1, 2) if axis == 0 else (0, 1)
    R[:, axis, axis] = 1.0
    R[:, i, i], R[:, i, j], R[:, j, i], R[:, j, j] = c, -s, s, c
    return R


def possible_views(geometry: StationGeometry, camera_id: str, readings: NDArray[np.float64],
                   max_obliquity_deg: float = 60.0, slack_deg: float = 2.0) -> NDArray[np.bool_]:
    """Which readings (n, 2: main, aux, deg) could show camera ``camera_id`` the whole board, for
    many readings at once: the camera on the board's side, every outline point in front within
    the widest ray angle of the sensor's edge (plus ``slack_deg``), and the obliquity within
    ``max_obliquity_deg``. Necessary for board_view(...).visible, not sufficient: it only spares
    board_view the readings that cannot pass."""
    r = np.asarray(readings, dtype=float).reshape(-1, 2)
    mounted = geometry.cameras[camera_id]
    cam = mounted.camera
    Rm, Ra = _rotations(2, r[:, 0]), _rotations(0, r[:, 1])
    C_b_t = Ra @ Rm if geometry.kinematics is Kinematics.OUTER_AUX_X else Rm @ Ra
    C_b_w = np.asarray(geometry.C_t_w) @ C_b_t
    C_k_w = C_b_w @ np.asarray(mounted.C_k_b)
    lever = np.array([0.0, 0.0, geometry.mount_height_mm]) + np.asarray(mounted.r_bk_b, dtype=float)
    r_wk_w = np.asarray(geometry.r_wt_w, dtype=float) + C_b_w @ lever
    pts = (np.asarray(geometry.board_outline_w, dtype=float)[None] - r_wk_w[:, None, :]) @ C_k_w  # (n, N, 3) camera frame
    w, h = cam.width, cam.height
    edge = np.r_[np.c_[np.linspace(-0.5, w - 0.5, 64), np.full(64, -0.5)], np.c_[np.linspace(-0.5, w - 0.5, 64), np.full(64, h - 0.5)],
                 np.c_[np.full(64, -0.5), np.linspace(-0.5, h - 0.5, 64)], np.c_[np.full(64, w - 0.5), np.linspace(-0.5, h - 0.5, 64)]]
    widest = np.degrees(np.arctan(np.hypot(*cam.normalized_rays(edge).T).max())) + slack_deg
    angle = np.degrees(np.arctan2(np.hypot(pts[..., 0], pts[..., 1]), pts[..., 2]))
    obliquity = np.degrees(np.arccos(np.clip(C_k_w[:, 2, 2], -1.0, 1.0)))
    return ((pts[..., 2] > 1e-6).all(axis=1) & (angle <= widest).all(axis=1) & (r_wk_w[:, 2] < 0)
            & (obliquity <= max_obliquity_deg + 1e-6))


@dataclass
class CameraPlan:
    """Planned turntable readings for one camera."""

    camera_id: str
    facing_deg: tuple[float, float]
    readings_deg: list[tuple[float, float]] = field(default_factory=list)


def find_facing_pose(geometry: StationGeometry, camera_id: str, step_deg: float = 2.5,
                     margin_px: float = 40.0) -> tuple[float, float] | None:
    """Readings (main, aux) at which the camera sees the whole board most squarely, or None.

    Searches main over one turn and aux over its limits on a ``step_deg`` grid, then a grid
    five times finer around the best; ties go to the smallest |main| + |aux|.
    """
    lo, hi = geometry.aux_limits_deg

    def best_of(mains: np.ndarray, auxes: np.ndarray) -> tuple[float, float] | None:
        scored = []
        grid = np.array([(round(float(m), 4), round(float(a), 4)) for m in mains for a in auxes]).reshape(-1, 2)
        for m_, a_ in grid[possible_views(geometry, camera_id, grid)]:
            m_, a_ = float(m_), float(a_)
            view = board_view(geometry, camera_id, m_, a_, margin_px)
            if view.visible:
                scored.append((round(view.obliquity_deg, 3), abs(m_) + abs(a_), m_, a_))
        return min(scored)[2:] if scored else None

    main_lo = max(geometry.main_limits_deg[0], -180.0)
    main_hi = min(geometry.main_limits_deg[1], main_lo + 360.0 - 1e-9)
    coarse = best_of(np.arange(main_lo, main_hi + 1e-9, step_deg), np.arange(lo, hi + 1e-9, step_deg))
    if coarse is None:
        return None
    m0, a0 = coarse
    fine = step_deg / 5
    return best_of(np.arange(max(main_lo, m0 - step_deg), min(main_hi, m0 + step_deg) + 1e-9, fine),
                   np.arange(max(lo, a0 - step_deg), min(hi, a0 + step_deg) + 1e-9, fine))


def _visible_interval(geometry: StationGeometry, camera_id: str, facing: tuple[float, float], axis: str,
                      step_deg: float, margin_px: float, span_deg: float) -> list[float]:
    """Readings of one axis (the other held at the facing value) that keep the board in view,
    contiguous with the facing pose."""
    m0, a0 = facing
    limits = geometry.aux_limits_deg if axis == "aux" else geometry.main_limits_deg
    values = [m0 if axis == "main" else a0]
    for direction in (+1, -1):
        x = values[0]
        while True:
            x = x + direction * step_deg
            if abs(x - values[0]) > span_deg or not (limits[0] <= x <= limits[1]):
                break
            m, a = (x, a0) if axis == "main" else (m0, x)
            if not board_view(geometry, camera_id, m, a, margin_px).visible:
                break
            values.append(x)
    return sorted(values)


def _spread(values: list[float], count: int) -> list[float]:
    """``count`` values from a sorted list, evenly spread over its range (ends included)."""
    if count >= len(values):
        return list(values)
    idx = np.round(np.linspace(0, len(values) - 1, count)).astype(int)
    return [values[i] for i in sorted(set(idx.tolist()))]


def plan_camera(geometry: StationGeometry, camera_id: str, count: int = 11, margin_px: float = 40.0,
                step_deg: float = 0.5, span_deg: float = 60.0) -> CameraPlan:
    """Plan ``count`` readings for one camera: a sweep of the main axis alone and a sweep of the
    auxiliary axis alone through the facing pose, each spread evenly over the range (within
    ``span_deg`` of the facing pose) that keeps the whole board in view.

    The facing pose is the zero pose when the camera sees the board there (camera Z in the
    paper), so its sweeps are the pure rotations about Z_t and X_t of Appendix A.1.
    Raises ValueError when the camera never sees the whole board, or over too small a range.
    """
    main_lo, main_hi = geometry.main_limits_deg
    if main_lo <= 0.0 <= main_hi and board_view(geometry, camera_id, 0.0, 0.0, margin_px).visible:
        facing: tuple[float, float] | None = (0.0, 0.0)
    else:
        facing = find_facing_pose(geometry, camera_id, margin_px=margin_px)
    if facing is None:
        raise ValueError(f"camera {camera_id!r} sees the whole board at no turntable reading within the limits")
    mains = _visible_interval(geometry, camera_id, facing, "main", step_deg, margin_px, span_deg)
    auxes = [a for a in _visible_interval(geometry, camera_id, facing, "aux", step_deg, margin_px, span_deg)
             if a != facing[1]]
    n_aux = min(len(auxes), count // 2)
    readings = [(facing[0], float(a)) for a in _spread(auxes, n_aux)]
    # Readings stay contiguous with the facing pose (never wrapped), so a sweep never crosses a seam.
    readings = [(float(round(m, 4)), float(round(a, 4))) for m, a in
                [(float(m), facing[1]) for m in _spread(mains, count - len(readings))] + readings]
    if len(readings) < min(count, 4):
        raise ValueError(
            f"camera {camera_id!r} sees the whole board over too small a range "
            f"(main {mains[0]:.1f}..{mains[-1]:.1f}°, aux {facing[1]:.1f}° +- {len(auxes) * step_deg / 2:.1f}°)"
        )
    return CameraPlan(camera_id, facing, readings)


def order_for_travel(readings: list[tuple[float, float]], start: tuple[float, float] = (0.0, 0.0),
                     speed_deg_s: tuple[float, float] = (20.0, 20.0)) -> list[tuple[float, float]]:
    """Greedy nearest-neighbour order of readings that keeps turntable travel time short.

    Both axes move at once, so a move costs the longer of the two axis times.
    """
    left = list(readings)
    order: list[tuple[float, float]] = []
    here = start
    while left:
        nxt = min(left, key=lambda r: max(abs(r[0] - here[0]) / speed_deg_s[0], abs(r[1] - here[1]) / speed_deg_s[1]))
        left.remove(nxt)
        order.append(nxt)
        here = nxt
    return order
