"""Information-based capture planning: turntable poses chosen, and ordered, by what they add.

Given a station's nominal numbers (geometry, turntable limits and motion profile, board) the
planner predicts the covariance of the joint estimator (solver/model.py, the same model as
solver/crlb.py) for any set of frames, and builds a capture greedily: at each step it takes
the candidate frame (a turntable pose any main/aux combination the limits allow at which a
camera sees the whole board with the margin, tilted views included) with the largest drop of
the criterion per second of table time, starting from where the table is; then drops what the
targets do not need, orders the rest for travel (2-opt) and exchanges one or two frames for one
wherever that keeps every target met in less motion. For "smaller σ in the same time" it first
meets today's σ in the least motion and spends the rest of the time budget on tighter targets.

The criterion (dimensionless): F = Σ_j log max(1, (σ_j / t_j)²) over the targets j: every
extrinsic component (C_k^b about x, y, z in rad, r_bk^b in mm, C_t^w, r_wt^w) and, per camera,
the intrinsics' projection uncertainty: the RMS over the observable image area of the 1σ
(px, per coordinate) with which the intrinsics' covariance alone moves the projection of a
fixed ray. F = 0 when every target is met; the plan stops there. Default targets are those
of today's plan (solver/planning.py's sweeps plus ten hand-held free frames per camera):
its σ on every extrinsic, and 1.5 times its projection uncertainty.

Time of a move: both axes at once, each on its trapezoid (speed, acceleration), the longer
counts, then the settling time; every frame also costs ``capture_s`` (trigger, transfer,
detection). Angles in degrees at the interface, lengths in mm, times in s.

Per frame, the nuisance parameters (the reading corrections under the turntable's accuracy
prior; a free frame's pose) are marginalised exactly (Schur complement), so the information
of a plan is the sum of its frames' information on the rig's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from solver.dataset import Gauge
from solver.frames import matrix_to_rotvec, rotvec_to_matrix
from solver.joint import SparseJacobian, column_groups, finite_difference_steps
from solver.model import CAMERA_BLOCK, INTRINSIC_NAMES, FrameObservation, ModelOptions, ParameterLayout
from solver.planning import StationGeometry, board_view, order_for_travel, plan_camera, possible_views

Array = NDArray[np.float64]

N_INTR = len(INTRINSIC_NAMES)
MIN_FRAMES_PER_CAMERA = 4
"""solver/calibrate.py refuses a camera with fewer frames."""


# --- the station as the planner sees it -------------------------------------------------------

@dataclass(frozen=True)
class MotionProfile:
    """The turntable's motion: trapezoid per axis (deg/s, deg/s²), settling (s), and a frame's capture time (s)."""

    max_speed_deg_s: float = 20.0
    accel_deg_s2: float = 10.0
    settle_s: float = 0.3
    capture_s: float = 0.5

    def axis_time_s(self, delta_deg: float) -> float:
        d, v, a = abs(float(delta_deg)), self.max_speed_deg_s, self.accel_deg_s2
        if d < 1e-9:
            return 0.0
        return 2.0 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a

    def move_time_s(self, start: tuple[float, float], end: tuple[float, float]) -> float:
        """Both axes move at once; the longer axis time, plus settling when anything moved."""
        t = max(self.axis_time_s(end[0] - start[0]), self.axis_time_s(end[1] - start[1]))
        return t + self.settle_s if t > 0 else 0.0

    def move_times_s(self, start: Array, end: Array) -> Array:
        """Move times (n, m) between readings ``start`` (n, 2) and ``end`` (m, 2), vectorised."""
        d = np.abs(np.asarray(end, float)[None, :, :] - np.asarray(start, float)[:, None, :])
        v, a = self.max_speed_deg_s, self.accel_deg_s2
        t = np.where(d <= v * v / a, 2.0 * np.sqrt(d / a), d / v + v / a).max(axis=2)
        return np.where(t > 1e-12, t + self.settle_s, 0.0)

    def sequence_time_s(self, readings: list[tuple[float, float]], start: tuple[float, float] = (0.0, 0.0)) -> float:
        """Motion time (moves and settling) of visiting ``readings`` in order from ``start``."""
        total, here = 0.0, start
        for r in readings:
            total += self.move_time_s(here, r)
            here = r
        return total


@dataclass(frozen=True)
class PlannerStation:
    """What the planner needs: nominal geometry, board corners (board frame, mm), motion, noise."""

    geometry: StationGeometry
    object_points: Array
    motion: MotionProfile = MotionProfile()
    reading_sigma_arcsec: float = 8.0
    corner_noise_px: float = 0.1
    margin_px: float = 40.0


@dataclass(frozen=True)
class Candidate:
    """One frame the plan may take: a turntable pose seen by a camera, or a hand-held board pose."""

    camera_id: str
    kind: str
    """``turntable`` or ``free``."""
    reading_deg: tuple[float, float] | None = None
    rvec: tuple[float, float, float] | None = None
    """Free frame: OpenCV board-to-camera rotation (rad) and translation (mm)."""
    tvec: tuple[float, float, float] | None = None
    centre_px: tuple[float, float] = (0.0, 0.0)
    """Where the board's centre lands in the image."""
    tilt_deg: float = 0.0
    """Angle between the optic axis and the board normal."""
    distance_mm: float = 0.0
    outline_px: tuple[tuple[float, float], ...] = ()


# --- candidates -------------------------------------------------------------------------------

def _outline_px(geometry: StationGeometry, camera_id: str, main: float, aux: float) -> Array:
    cam = geometry.cameras[camera_id].camera
    C_k_w, r_wk_w = geometry.camera_pose(camera_id, main, aux)
    uv, _ = cam.project_world(geometry.board_outline_w, C_k_w, r_wk_w)
    return uv


def turntable_candidates(station: PlannerStation, step_deg: float = 5.0,
                         extra: list[tuple[float, float]] | None = None) -> list[Candidate]:
    """Every (camera, reading) on a ``step_deg`` grid (main over one turn within its limits, aux
    over its limits, both ends included) at which the camera sees the whole board with the margin."""
    g = station.geometry
    main_lo = max(g.main_limits_deg[0], -180.0)
    main_hi = min(g.main_limits_deg[1], main_lo + 360.0 - 1e-6)
    mains = np.unique(np.r_[np.arange(main_lo, main_hi + 1e-9, step_deg), np.clip(0.0, main_lo, main_hi)])
    lo, hi = g.aux_limits_deg
    auxes = np.unique(np.r_[np.arange(math.ceil(lo / step_deg) * step_deg, hi + 1e-9, step_deg), lo, hi,
                            np.clip(0.0, lo, hi)])
    readings = [(round(float(m), 4), round(float(a), 4)) for m in mains for a in auxes]
    readings += [r for r in (extra or []) if r not in readings]
    out = []
    grid = np.array(readings, dtype=float).reshape(-1, 2)
    for cid in sorted(g.cameras):
        possible = possible_views(g, cid, grid)
        for (m, a), maybe in zip(readings, possible):
            if not maybe:
                continue
            view = board_view(g, cid, m, a, station.margin_px)
            if not view.visible:
                continue
            uv = _outline_px(g, cid, m, a)
            _, r_wk_w = g.camera_pose(cid, m, a)
            out.append(Candidate(cid, "turntable", (m, a), centre_px=tuple(uv.mean(axis=0)),
                                 tilt_deg=view.obliquity_deg, distance_mm=float(abs(r_wk_w[2])),
                                 outline_px=tuple(map(tuple, uv))))
    return out


def _free_candidate(station: PlannerStation, camera_id: str, R_board_to_cam: Array, aim_px: tuple[float, float],
                    distance_mm: float) -> Candidate | None:
    cam = station.geometry.cameras[camera_id].camera
    outline = station.geometry.board_outline_w
    centre = outline.mean(axis=0)
    ray = cam.normalized_rays(np.array([aim_px]))[0]
    aim = np.array([ray[0], ray[1], 1.0])
    t = aim / np.linalg.norm(aim) * distance_mm - R_board_to_cam @ centre
    rvec = matrix_to_rotvec(R_board_to_cam)
    uv, _ = cv2.projectPoints(outline.astype(np.float64), rvec, t, cam.K, cam.dist)
    uv = uv.reshape(-1, 2)
    front = (outline @ R_board_to_cam.T + t)[:, 2] > 1e-6
    if not (front.all() and cam.inside(uv, station.margin_px).all()):
        return None
    tilt = float(np.degrees(np.arccos(np.clip(abs(R_board_to_cam[2, 2]), 0.0, 1.0))))
    return Candidate(camera_id, "free", None, tuple(map(float, rvec)), tuple(map(float, t)),
                     centre_px=tuple(map(float, uv.mean(axis=0))), tilt_deg=tilt, distance_mm=distance_mm,
                     outline_px=tuple(map(tuple, uv)))


def free_candidates(station: PlannerStation, camera_id: str, distances_mm: tuple[float, ...] = (350.0, 500.0),
                    tilt_deg: float = 30.0) -> list[Candidate]:
    """Hand-held board poses a technician can be asked for: the board's centre on a 3 x 3 grid
    of the image, at ``distances_mm``, square to the camera or tilted by ``tilt_deg`` about the
    image's x or y axis (either way); only poses that keep the whole board in view."""
    cam = station.geometry.cameras[camera_id].camera
    tilts = [np.zeros(3)] + [s * np.radians(tilt_deg) * np.eye(3)[i] for i in (0, 1) for s in (1, -1)]
    out = []
    for d in distances_mm:
        for fy in (0.25, 0.5, 0.75):
            for fx in (0.25, 0.5, 0.75):
                for tv in tilts:
                    c = _free_candidate(station, camera_id, rotvec_to_matrix(tv), (fx * cam.width, fy * cam.height), d)
                    if c is not None:
                        out.append(c)
    return out


def typical_free_frames(station: PlannerStation, camera_id: str, count: int = 10, seed: int = 0,
                        distance_mm: tuple[float, float] = (300.0, 600.0), max_tilt_deg: float = 35.0,
                        max_tries: int = 2000) -> list[Candidate]:
    """``count`` hand-held board poses as a technician takes them today (the simulator's model:
    300..600 mm, tilted up to 35° about a random in-plane axis, turned in-plane, centre within
    the middle half of the image), drawn from ``seed``; the free frames of today's plan."""
    cam = station.geometry.cameras[camera_id].camera
    rng = np.random.default_rng(seed)
    out: list[Candidate] = []
    for _ in range(max_tries):
        if len(out) == count:
            break
        d = rng.uniform(*distance_mm)
        phi = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(0.3, 1.0) * max_tilt_deg)
        spin = rng.uniform(-np.pi, np.pi)
        R = rotvec_to_matrix(tilt * np.array([np.cos(phi), np.sin(phi), 0.0])) @ rotvec_to_matrix([0.0, 0.0, spin])
        aim = ((0.5 + rng.uniform(-0.25, 0.25)) * cam.width, (0.5 + rng.uniform(-0.25, 0.25)) * cam.height)
        c = _free_candidate(station, camera_id, R, aim, d)
        if c is not None:
            out.append(c)
    return out


# --- information ---------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameInformation:
    """A frame's Fisher information on the rig's parameters, its own nuisances marginalised."""

    index: NDArray[np.int_]
    """Which rig parameters (rows/columns of the rig's information) this block touches."""
    block: Array


@dataclass
class RigModel:
    """The rig's parameters (per camera 9 intrinsics, ρ_k, r_bk^b; then τ, r_wt^w) at the nominal values."""

    camera_ids: list[str]
    names: list[str]
    size: int

    def camera_slice(self, camera_id: str) -> slice:
        o = self.camera_ids.index(camera_id) * CAMERA_BLOCK
        return slice(o, o + CAMERA_BLOCK)

    def extrinsic_index(self) -> NDArray[np.int_]:
        idx = [k * CAMERA_BLOCK + N_INTR + j for k in range(len(self.camera_ids)) for j in range(6)]
        return np.array(idx + list(range(len(self.camera_ids) * CAMERA_BLOCK, self.size)))


def _layout(station: PlannerStation, candidates: list[Candidate]) -> tuple[ParameterLayout, Array]:
    g = station.geometry
    camera_ids = sorted(g.cameras)
    obj = np.asarray(station.object_points, dtype=float)
    frames = [FrameObservation(f"c{n}", c.camera_id, c.kind, c.reading_deg, obj, np.zeros((len(obj), 2)))
              for n, c in enumerate(candidates)]
    layout = ParameterLayout(camera_ids=camera_ids, frames=frames, gauge=Gauge(mount_height_mm=g.mount_height_mm),
                             options=ModelOptions(kinematics=g.kinematics,
                                                  reading_sigma_arcsec=max(station.reading_sigma_arcsec, 1e-3)),
                             C_k_b0={c: np.asarray(g.cameras[c].C_k_b) for c in camera_ids},
                             C_t_w0=np.asarray(g.C_t_w))
    x = np.zeros(layout.size)
    for k, c in enumerate(camera_ids):
        cam = g.cameras[c].camera
        dist = np.zeros(5)
        d = np.asarray(cam.dist, dtype=float).ravel()[:5]
        dist[:len(d)] = d
        o = layout.camera_offset(k)
        x[o:o + N_INTR] = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], *dist]
        x[o + 12:o + 15] = g.cameras[c].r_bk_b
    x[layout.o_turntable + 3:layout.o_turntable + 6] = g.r_wt_w
    for n, i in enumerate(layout.free_frames):
        c = candidates[i]
        x[layout.o_free + 6 * n:layout.o_free + 6 * n + 6] = np.r_[c.rvec, c.tvec]
    return layout, x


def frame_information(station: PlannerStation, candidates: list[Candidate]) -> tuple[RigModel, list[FrameInformation]]:
    """Each candidate's information on the rig's parameters at the nominal calibration, for
    corners of 1σ ``corner_noise_px`` per coordinate (the Jacobian of solver/model.py's residuals)."""
    if not candidates:
        raise ValueError("no candidate frames")
    layout, x = _layout(station, candidates)
    fun = lambda p: layout.residuals(p, station.corner_noise_px)  # noqa: E731
    J = SparseJacobian(fun, layout.sparsity(), column_groups(layout),
                       lambda p: finite_difference_steps(layout, p))(x).tocsr()
    G = layout.o_readings
    names = layout.names()[:G]
    rig = RigModel(layout.camera_ids, names, G)
    counts = np.array([len(f.object_points) for f in layout.frames])
    starts = np.r_[0, np.cumsum(counts)]
    n_pix = 2 * layout.n_corners
    tt_pos = {i: n for n, i in enumerate(layout.tt_frames)}
    free_pos = {i: n for n, i in enumerate(layout.free_frames)}
    out = []
    for i, f in enumerate(layout.frames):
        k = layout.camera_ids.index(f.camera_id)
        rows = list(range(2 * starts[i], 2 * starts[i + 1]))
        o = layout.camera_offset(k)
        if f.kind == "turntable":
            n = tt_pos[i]
            glob = list(range(o, o + CAMERA_BLOCK)) + list(range(layout.o_turntable, layout.o_turntable + 6))
            loc = [layout.o_readings + 2 * n, layout.o_readings + 2 * n + 1]
            rows += [n_pix + 2 * n, n_pix + 2 * n + 1]
        else:
            n = free_pos[i]
            glob = list(range(o, o + N_INTR))
            loc = list(range(layout.o_free + 6 * n, layout.o_free + 6 * n + 6))
        Jf = J[rows][:, glob + loc].toarray()
        A = Jf.T @ Jf
        ng = len(glob)
        Agg, Agl, All = A[:ng, :ng], A[:ng, ng:], A[ng:, ng:]
        block = Agg - Agl @ np.linalg.solve(All, Agl.T)
        out.append(FrameInformation(np.array(glob), 0.5 * (block + block.T)))
    return rig, out


def _projection_gradients(camera, pixels: Array) -> Array:  # noqa: ANN001 - a PinholeCamera
    """d(u, v)/d(fx, fy, cx, cy, k1, k2, p1, p2, k3) at the rays through ``pixels`` (M, 2): (M, 2, 9)."""
    xy = camera.normalized_rays(pixels)
    x, y = xy[:, 0], xy[:, 1]
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    d = np.zeros(5)
    dd = np.asarray(camera.dist, dtype=float).ravel()[:5]
    d[:len(dd)] = dd
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    G = np.zeros((len(x), 2, 9))
    one = np.ones_like(x)
    G[:, 0, 0], G[:, 0, 2] = xd, one
    G[:, 1, 1], G[:, 1, 3] = yd, one
    G[:, 0, 4], G[:, 0, 5], G[:, 0, 8] = fx * x * r2, fx * x * r2**2, fx * x * r2**3
    G[:, 1, 4], G[:, 1, 5], G[:, 1, 8] = fy * y * r2, fy * y * r2**2, fy * y * r2**3
    G[:, 0, 6], G[:, 0, 7] = fx * 2 * x * y, fx * (r2 + 2 * x * x)
    G[:, 1, 6], G[:, 1, 7] = fy * (r2 + 2 * y * y), fy * 2 * x * y
    return G


AREA_CELL_PX = 32


def covered_pixels(camera, outlines: list[Array], cell_px: int = AREA_CELL_PX) -> Array:  # noqa: ANN001
    """Centres (M, 2) px of the ``cell_px`` cells of the image inside at least one board outline."""
    w, h = camera.width // cell_px, camera.height // cell_px
    mask = np.zeros((h, w), np.uint8)
    for uv in outlines:
        pts = np.round(np.asarray(uv, dtype=float) / cell_px - 0.5).astype(np.int32)
        cv2.fillConvexPoly(mask, cv2.convexHull(pts), 1)
    j, i = np.nonzero(mask)
    return np.stack([(i + 0.5) * cell_px, (j + 0.5) * cell_px], axis=1).astype(float)


def projection_weight(camera, pixels: Array) -> Array:  # noqa: ANN001
    """W (9, 9) with trace(W Σ_intr) = the mean over ``pixels`` of the projection variance per coordinate (px²)."""
    if len(pixels) == 0:
        return np.zeros((9, 9))
    G = _projection_gradients(camera, pixels)
    return np.einsum("mai,maj->ij", G, G) / (2.0 * len(pixels))


# --- prediction ------------------------------------------------------------------------------

@dataclass
class Prediction:
    """The predicted 1σ of a plan (the Cramér-Rao bound at the nominal calibration)."""

    names: list[str]
    sigma: Array
    """Per rig parameter, the layout's units (px, unitless, rad, mm); inf where unconstrained."""
    projection_px: dict[str, float]
    """Per camera: RMS over its area of the intrinsics' projection 1σ (px, per coordinate)."""
    area_px: dict[str, Array] = field(default_factory=dict)
    camera_ids: list[str] = field(default_factory=list)

    def camera(self, camera_id: str) -> dict[str, list[float]]:
        o = self.camera_ids.index(camera_id) * CAMERA_BLOCK
        s = self.sigma
        return {"intrinsics": s[o:o + N_INTR].tolist(),
                "rotation_body_deg": np.degrees(s[o + N_INTR:o + N_INTR + 3]).tolist(),
                "position_in_body_mm": s[o + N_INTR + 3:o + CAMERA_BLOCK].tolist(),
                "projection_px": [self.projection_px[camera_id]]}

    def turntable(self) -> dict[str, list[float]]:
        o = len(self.camera_ids) * CAMERA_BLOCK
        return {"rotation_deg": np.degrees(self.sigma[o:o + 3]).tolist(),
                "origin_in_world_mm": self.sigma[o + 3:o + 6].tolist()}

    def extrinsics(self) -> dict[str, float]:
        """Every extrinsic component's 1σ, rotations in degrees, positions in mm."""
        out = {}
        for c in self.camera_ids:
            b = self.camera(c)
            for a, v in zip("xyz", b["rotation_body_deg"]):
                out[f"{c}.rotation_body_{a}_deg"] = v
            for a, v in zip("xyz", b["position_in_body_mm"]):
                out[f"{c}.r_bk_b_{a}_mm"] = v
        t = self.turntable()
        for a, v in zip("xyz", t["rotation_deg"]):
            out[f"C_t_w.rotation_{a}_deg"] = v
        for a, v in zip("xyz", t["origin_in_world_mm"]):
            out[f"r_wt_w_{a}_mm"] = v
        return out


def _covariance(info: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Covariance of a (possibly singular) information matrix, and which parameters it constrains."""
    d = np.sqrt(np.clip(np.diag(info), 0, None))
    ok = d > 0
    scale = np.where(ok, d, 1.0)
    A = info / np.outer(scale, scale)
    eig, vec = np.linalg.eigh(A)
    good = eig > 1e-10 * max(eig[-1], 1e-300)
    inv = (vec[:, good] / eig[good]) @ vec[:, good].T
    null = vec[:, ~good]
    constrained = ok & (np.sum(null**2, axis=1) < 1e-6 if null.size else ok)
    return inv / np.outer(scale, scale), constrained


def predict(rig: RigModel, infos: list[FrameInformation], weights: dict[str, Array],
            areas: dict[str, Array] | None = None) -> Prediction:
    """The bound of a plan from its frames' information; unconstrained parameters get σ = inf."""
    info = np.zeros((rig.size, rig.size))
    for f in infos:
        info[np.ix_(f.index, f.index)] += f.block
    cov, constrained = _covariance(info)
    sigma = np.where(constrained, np.sqrt(np.clip(np.diag(cov), 0, None)), np.inf)
    proj = {}
    for c in rig.camera_ids:
        s = rig.camera_slice(c)
        intr = slice(s.start, s.start + N_INTR)
        proj[c] = (float(np.sqrt(max(np.trace(weights[c] @ cov[intr, intr]), 0.0)))
                   if constrained[intr].all() else math.inf)
    return Prediction(rig.names, sigma, proj, dict(areas or {}), list(rig.camera_ids))


# --- the greedy planner --------------------------------------------------------------------

PRIOR_SIGMA = {"f": 200.0, "c": 100.0, "k": 1.0, "p": 0.05, "rot": 0.2, "pos": 200.0}
"""Weak prior (px, unitless, rad, mm) that keeps the greedy's first steps finite; no reported figure uses it."""


def _prior(rig: RigModel) -> Array:
    s = []
    for _ in rig.camera_ids:
        s += [PRIOR_SIGMA["f"]] * 2 + [PRIOR_SIGMA["c"]] * 2 + [PRIOR_SIGMA["k"]] * 2 + [PRIOR_SIGMA["p"]] * 2
        s += [PRIOR_SIGMA["k"]] + [PRIOR_SIGMA["rot"]] * 3 + [PRIOR_SIGMA["pos"]] * 3
    s += [PRIOR_SIGMA["rot"]] * 3 + [PRIOR_SIGMA["pos"]] * 3
    return np.diag(1.0 / np.square(s))


@dataclass(frozen=True)
class Targets:
    """The 1σ the plan must reach: per extrinsic rig parameter (layout units), per camera's projection (px)."""

    extrinsic: Array
    """(rig.size,) target σ; only the extrinsic entries are used."""
    projection_px: dict[str, float]


@dataclass(frozen=True)
class PlannedPose:
    """One frame of a plan, in capture order, with the bound after it."""

    camera_id: str
    kind: str
    reading_deg: tuple[float, float] | None
    move_s: float
    worst_ratio: float
    """max over the targets of σ / target after this frame (≤ 1: every target met)."""
    worst: str
    """Which target that is."""
    candidate: Candidate


@dataclass
class FreeFrameRequest:
    """A hand-held frame the planner asks for: where the board's centre goes in the image, how tilted, how far."""

    camera_id: str
    centre_px: tuple[float, float]
    tilt_deg: float
    tilt_axis: str
    distance_mm: float
    candidate: Candidate | None = None


@dataclass
class InfoPlan:
    poses: list[PlannedPose]
    motion_s: float
    """Moves and settling, from the start pose through every turntable frame."""
    prediction: Prediction
    targets: Targets
    met: bool
    shortfall: list[str]
    """What the turntable alone cannot reach, with the figures (empty when ``met``)."""
    free_requests: list[FreeFrameRequest] = field(default_factory=list)
    free_prediction: Prediction | None = None
    """The bound with the requested free frames added."""
    fixed_free: list[Candidate] = field(default_factory=list)
    """Free frames the plan counts on (today's, when kept)."""

    def readings(self) -> list[tuple[str, float, float]]:
        return [(p.camera_id, *p.reading_deg) for p in self.poses if p.kind == "turntable"]

    def target_extrinsics(self) -> dict[str, float]:
        """The target 1σ of every extrinsic component, keyed and in units as Prediction.extrinsics() (deg, mm)."""
        p = self.prediction
        return Prediction(p.names, np.asarray(self.targets.extrinsic, float), dict(self.targets.projection_px),
                          camera_ids=list(p.camera_ids)).extrinsics()

    def frames_per_camera(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self.poses:
            out[p.camera_id] = out.get(p.camera_id, 0) + 1
        return out


class _Greedy:
    """The criterion and its per-candidate change under one added frame (Woodbury, batched per camera)."""

    def __init__(self, rig: RigModel, targets: Targets, weights: dict[str, Array]) -> None:
        self.rig, self.weights = rig, weights
        self.ext = rig.extrinsic_index()
        self.t_ext = targets.extrinsic[self.ext]
        self.t_proj = np.array([targets.projection_px[c] for c in rig.camera_ids])
        self.intr = [np.arange(rig.camera_slice(c).start, rig.camera_slice(c).start + N_INTR) for c in rig.camera_ids]
        self.target_names = [rig.names[i] for i in self.ext] + [f"{c}.projection" for c in rig.camera_ids]

    def ratios_sq(self, cov: Array) -> Array:
        d = np.diag(cov)[self.ext] / self.t_ext**2
        p = np.array([np.trace(self.weights[c] @ cov[np.ix_(i, i)]) for c, i in zip(self.rig.camera_ids, self.intr)])
        return np.r_[d, p / self.t_proj**2]

    @staticmethod
    def criterion(r2: Array) -> Array:
        return np.sum(np.log(np.maximum(r2, 1.0)), axis=-1)

    def after(self, cov: Array, index: NDArray[np.int_], blocks: Array) -> Array:
        """Squared ratios (n, targets) after adding each of ``blocks`` (n, m, m) on ``index``."""
        S = cov[np.ix_(index, index)]
        m = len(index)
        M = np.linalg.solve(np.eye(m)[None] + blocks @ S[None], blocks)       # I (I + S I)^-1 = (I + I S)^-1 I
        C = cov[:, index]                                                    # (G, m)
        Ce = C[self.ext]                                                     # (J, m)
        dd = np.einsum("ja,naj->nj", Ce, M @ Ce.T)
        r_ext = (np.diag(cov)[self.ext][None] - dd) / self.t_ext**2
        r_proj = []
        Mflat = M.reshape(len(M), -1)
        for c, i in zip(self.rig.camera_ids, self.intr):
            Q = C[i].T @ self.weights[c] @ C[i]                              # (m, m)
            r_proj.append((np.trace(self.weights[c] @ cov[np.ix_(i, i)]) - Mflat @ Q.T.ravel()))
        return np.c_[r_ext, np.stack(r_proj, axis=1) / self.t_proj[None] ** 2]


def _structurally_complete(chosen: list[Candidate], camera_ids: list[str]) -> bool:
    """What solver/calibrate.py's check_frames demands: ≥ 4 frames a camera, a turntable frame
    each, two distinct main and two distinct aux readings."""
    tt = [c.reading_deg for c in chosen if c.kind == "turntable"]
    for cid in camera_ids:
        mine = [c for c in chosen if c.camera_id == cid]
        if len(mine) < MIN_FRAMES_PER_CAMERA or not any(c.kind == "turntable" for c in mine):
            return False
        if len({c.reading_deg[1] for c in mine if c.kind == "turntable"}) < 2:
            return False
    return len({round(m, 3) for m, _ in tt}) >= 2 and len({round(a, 3) for _, a in tt}) >= 2


def greedy_plan(rig: RigModel, candidates: list[Candidate], infos: list[FrameInformation], targets: Targets,
                weights: dict[str, Array], motion: MotionProfile, *, fixed: list[int] = (),
                start: tuple[float, float] = (0.0, 0.0), max_frames: int = 90,
                time_budget_s: float | None = None, min_gain: float = 0.02,
                time_exponent: float = 1.0, initial: list[int] = ()) -> tuple[list[PlannedPose], Array]:
    """Greedy: repeatedly take the turntable candidate with the largest drop of the criterion per
    second it adds to the capture (inserted where in the tour from ``start`` it lengthens the
    motion least, plus its capture time), until every target is met and the capture is
    one the solver accepts, or no frame cuts the criterion by ``min_gain`` (2 %: one target's σ²
    by 2 %) or by a quarter of what is left of it, or ``max_frames``, or the motion time would pass ``time_budget_s``. ``fixed`` frames
    (e.g. today's free frames) count from the start; ``initial`` turntable frames (in tour order)
    are already in the tour and the greedy adds to them. Returns the poses in tour order (``initial``
    ones included) and the information."""
    g = _Greedy(rig, targets, weights)
    info = _prior(rig)
    for i in list(fixed) + list(initial):
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
    fixed_set = set(fixed) | set(initial)
    left = [i for i, c in enumerate(candidates) if c.kind == "turntable" and i not in fixed_set]
    by_index: dict[tuple[int, ...], list[int]] = {}
    for i in left:
        by_index.setdefault(tuple(infos[i].index), []).append(i)
    groups = {k: (np.array(k), np.stack([infos[i].block for i in v]), np.array(v)) for k, v in by_index.items()}
    alive = {k: np.ones(len(v[2]), bool) for k, v in groups.items()}
    chosen = [candidates[i] for i in list(fixed) + list(initial)]
    poses = [PlannedPose(candidates[i].camera_id, candidates[i].kind, candidates[i].reading_deg, 0.0, math.inf, "",
                         candidates[i]) for i in initial]
    # the capture order so far, from the start pose: a new frame goes where it costs least
    tour = [start] + [candidates[i].reading_deg for i in initial]
    reading = np.array([c.reading_deg if c.reading_deg is not None else start for c in candidates], dtype=float)
    for _ in range(max_frames):
        cov = np.linalg.inv(info)
        r2_now = g.ratios_sq(cov)
        f_now = g.criterion(r2_now)
        complete = _structurally_complete(chosen, rig.camera_ids)
        if f_now <= 1e-12 and complete:
            break
        T = np.array(tour)
        legs = np.r_[motion.move_times_s(T[:-1], T[1:]).diagonal() if len(T) > 1 else np.zeros(0), 0.0]
        spent = float(legs.sum())
        best = None
        for k, (index, blocks, ids) in groups.items():
            live = alive[k]
            if not live.any():
                continue
            r2 = g.after(cov, index, blocks[live])
            gain = f_now - g.criterion(r2)
            if not complete:  # before the solver would accept the capture, frames it needs count too
                need = np.array([_needed(candidates[i], chosen, rig.camera_ids) for i in ids[live]])
                gain = gain + need * max(f_now, 1.0)
            extra, pos = _insertion_times(motion, T, reading[ids[live]])      # inserted after tour[pos]
            dt = extra + motion.capture_s
            score = gain / dt ** time_exponent
            if time_budget_s is not None:
                score = np.where(spent + dt - motion.capture_s > time_budget_s, -np.inf, score)
            j = int(np.argmax(score))
            if best is None or score[j] > best[0]:
                best = (score[j], k, int(np.nonzero(live)[0][j]), gain[j], r2[j], int(pos[j]))
        if best is None or not np.isfinite(best[0]) or (best[3] < min(min_gain, 0.25 * f_now) and complete):
            break
        _, k, j, _, r2, at = best
        alive[k][j] = False
        i = int(groups[k][2][j])
        c = candidates[i]
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
        ratios = np.sqrt(np.maximum(r2, 0))
        w = int(np.argmax(ratios))
        poses.insert(at, PlannedPose(c.camera_id, c.kind, c.reading_deg, 0.0, float(ratios[w]), g.target_names[w], c))
        tour.insert(at + 1, c.reading_deg)
        chosen.append(c)
    return poses, info - _prior(rig)


def _needed(c: Candidate, chosen: list[Candidate], camera_ids: list[str]) -> float:
    """1 when ``c`` supplies something the solver's structural checks still miss, else 0."""
    mine = [x for x in chosen if x.camera_id == c.camera_id]
    if len(mine) < MIN_FRAMES_PER_CAMERA and c.reading_deg not in {x.reading_deg for x in mine}:
        return 1.0
    auxes = {x.reading_deg[1] for x in mine if x.kind == "turntable"}
    if len(auxes) < 2 and c.reading_deg[1] not in auxes:
        return 1.0
    tt = [x.reading_deg for x in chosen if x.kind == "turntable"]
    if len({m for m, _ in tt}) < 2 and c.reading_deg[0] not in {m for m, _ in tt}:
        return 1.0
    return 0.0


def request_free_frames(rig: RigModel, infos: list[FrameInformation], info: Array, candidates: list[Candidate],
                        targets: Targets, weights: dict[str, Array], camera_id: str,
                        max_frames: int = 12) -> tuple[list[int], Array]:
    """The fewest hand-held frames (greedy, by criterion drop) from ``candidates`` of ``camera_id``
    that bring the criterion to zero, added to ``info``; their indices and the new information."""
    g = _Greedy(rig, targets, weights)
    info = info.copy()
    mine = [i for i, c in enumerate(candidates) if c.kind == "free" and c.camera_id == camera_id]
    chosen: list[int] = []
    prior = _prior(rig)
    for _ in range(max_frames):
        cov = np.linalg.inv(info + prior)
        r2_now = g.ratios_sq(cov)
        # Only this camera's targets: another camera's shortfall is that camera's request.
        own = np.array([n.startswith(camera_id + ".") for n in g.target_names])
        f_now = g.criterion(r2_now[own])
        if f_now <= 1e-12 or not mine:
            break
        index = infos[mine[0]].index
        r2 = g.after(cov, index, np.stack([infos[i].block for i in mine]))
        j = int(np.argmax(f_now - g.criterion(r2[:, own])))
        i = mine.pop(j)
        chosen.append(i)
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
    return chosen, info


# --- the whole thing -----------------------------------------------------------------------

@dataclass
class Baseline:
    """Today's plan: solver/planning.py's sweeps, ordered for travel, plus hand-held free frames."""

    readings: list[tuple[str, float, float]]
    free: list[Candidate]
    motion_s: float
    prediction: Prediction
    prediction_without_free: Prediction


def today_readings(station: PlannerStation, per_camera: int = 11) -> list[tuple[str, float, float]]:
    """(camera, main, aux) of today's turntable frames in capture order (as procedures/cpc.py orders them)."""
    g = station.geometry
    frames = []
    for cid in sorted(g.cameras):
        plan = plan_camera(g, cid, per_camera, station.margin_px)
        frames += [(cid, m, a) for m, a in plan.readings_deg]
    order = order_for_travel([(m, a) for _, m, a in frames], speed_deg_s=(station.motion.max_speed_deg_s,) * 2)
    by_reading: dict[tuple[float, float], list] = {}
    for f in frames:
        by_reading.setdefault((f[1], f[2]), []).append(f)
    return [by_reading[r].pop(0) for r in order]


@dataclass
class Planning:
    """Everything computed once for a station: candidates, their information, areas, today's plan."""

    station: PlannerStation
    rig: RigModel
    candidates: list[Candidate]
    infos: list[FrameInformation]
    weights: dict[str, Array]
    areas: dict[str, Array]
    baseline: Baseline


def prepare(station: PlannerStation, step_deg: float = 2.5, free_per_camera: int = 10, seed: int = 0) -> Planning:
    """Candidates (turntable grid, today's readings, hand-held grid, today's free frames), their
    information, each camera's observable area, and today's plan with its bound."""
    today = today_readings(station)
    cands = turntable_candidates(station, step_deg, extra=[(m, a) for _, m, a in today])
    g = station.geometry
    seen = {c.camera_id for c in cands}
    missing = sorted(set(g.cameras) - seen)
    if missing:
        raise ValueError(f"camera(s) {', '.join(missing)} see the whole board at no turntable reading within the limits")
    typical = {cid: typical_free_frames(station, cid, free_per_camera, seed) for cid in sorted(g.cameras)}
    grid = {cid: free_candidates(station, cid) for cid in sorted(g.cameras)}
    all_c = cands + [c for cid in sorted(g.cameras) for c in typical[cid] + grid[cid]]
    rig, infos = frame_information(station, all_c)
    areas = {cid: covered_pixels(g.cameras[cid].camera, [np.array(c.outline_px) for c in cands if c.camera_id == cid])
             for cid in sorted(g.cameras)}
    weights = {cid: projection_weight(g.cameras[cid].camera, areas[cid]) for cid in sorted(g.cameras)}
    pos = {(c.camera_id, c.reading_deg): i for i, c in enumerate(cands)}
    today_idx = [pos[(cid, (m, a))] for cid, m, a in today]
    free_idx = [all_c.index(c) for cid in sorted(g.cameras) for c in typical[cid]]
    base = Baseline(
        readings=today, free=[all_c[i] for i in free_idx],
        motion_s=station.motion.sequence_time_s([(m, a) for _, m, a in today]),
        prediction=predict(rig, [infos[i] for i in today_idx + free_idx], weights, areas),
        prediction_without_free=predict(rig, [infos[i] for i in today_idx], weights, areas))
    return Planning(station, rig, all_c, infos, weights, areas, base)


def default_targets(planning: Planning, projection_factor: float = 1.5) -> Targets:
    """Today's plan's σ on every extrinsic, and ``projection_factor`` times its projection uncertainty."""
    p = planning.baseline.prediction
    return Targets(extrinsic=p.sigma.copy(),
                   projection_px={c: projection_factor * v for c, v in p.projection_px.items()})


HANDS_FREE_MAX_FRAMES = 45


def plan_capture(planning: Planning, *, free_frames: bool = True, targets: Targets | None = None,
                 max_frames: int | None = None, time_budget_s: float | None = None,
                 floor: Targets | None = None, exchange: bool = True) -> InfoPlan:
    """The information-based plan: with ``free_frames`` today's hand-held frames are kept and the
    turntable frames only add what they lack; without, the turntable alone, and where it cannot
    reach a target the shortfall is stated with the figures and the fewest free frames that close
    the gap are requested (where in the image, how tilted, how far).

    Greedy selection, then frames the targets do not need are dropped (last chosen first), the
    rest ordered for travel (nearest neighbour, then 2-opt on the motion profile's times) and, when
    every target is met and ``exchange``, improved by exchanges (one or two frames for one) that
    keep every target met and shorten the motion.
    ``time_budget_s`` stops the greedy once the motion time of the chosen frames would exceed it;
    with ``floor`` (e.g. today's σ), the plan first meets ``floor`` in the least motion, then spends
    the rest of ``time_budget_s`` on ``targets``: no σ ends above ``floor``'s.
    ``max_frames`` caps the turntable frames (default 90 with free frames, 45 hands-free: past that a
    hand-held frame or two buys more than another minute of turning).
    """
    if max_frames is None:
        max_frames = 90 if free_frames else HANDS_FREE_MAX_FRAMES
    t = targets or default_targets(planning)
    cands, infos, rig = planning.candidates, planning.infos, planning.rig
    motion_profile = planning.station.motion
    fixed = [cands.index(c) for c in planning.baseline.free] if free_frames else []

    def least_motion(goal: Targets) -> list[int]:
        poses, _ = greedy_plan(rig, cands, infos, goal, planning.weights, motion_profile, fixed=fixed,
                               max_frames=max_frames, time_budget_s=None if floor is not None else time_budget_s)
        chosen = [cands.index(p.candidate) for p in poses]
        chosen = _prune(rig, cands, infos, goal, planning.weights, fixed, chosen)
        chosen = _order(cands, chosen, motion_profile)
        if exchange:
            chosen = _exchange(rig, cands, infos, goal, planning.weights, motion_profile, fixed, chosen)
        return chosen

    if floor is None:
        chosen_idx = least_motion(t)
    else:
        first = least_motion(floor)
        poses, _ = greedy_plan(rig, cands, infos, t, planning.weights, motion_profile, fixed=fixed,
                               max_frames=max_frames, time_budget_s=time_budget_s, initial=first)
        chosen_idx = _order(cands, [cands.index(p.candidate) for p in poses], motion_profile)
    poses = _trajectory(rig, cands, infos, t, planning.weights, motion_profile, fixed, chosen_idx)
    info = np.zeros((rig.size, rig.size))
    for i in fixed + chosen_idx:
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
    chosen = [infos[i] for i in fixed + chosen_idx]
    prediction = predict(rig, chosen, planning.weights, planning.areas)
    shortfall = _shortfall(prediction, t)
    motion = motion_profile.sequence_time_s([p.reading_deg for p in poses if p.kind == "turntable"])
    plan = InfoPlan(poses, motion, prediction, t, met=not shortfall, shortfall=shortfall,
                    fixed_free=[cands[i] for i in fixed])
    if shortfall and not free_frames:
        extra: list[int] = []
        short_cams = sorted({s.split(".")[0] for s in shortfall if s.split(".")[0] in rig.camera_ids})
        for cid in short_cams:
            idx, info = request_free_frames(rig, infos, info, cands, t, planning.weights, cid)
            extra += idx
        for i in extra:
            c = cands[i]
            rv = np.asarray(c.rvec)
            axis = "none" if c.tilt_deg < 1 else ("image x" if abs(rv[0]) > abs(rv[1]) else "image y")
            sign = "" if axis == "none" else ("+" if rv[0 if axis == "image x" else 1] > 0 else "-")
            plan.free_requests.append(FreeFrameRequest(c.camera_id, c.centre_px, c.tilt_deg, sign + axis, c.distance_mm, c))
        plan.free_prediction = predict(rig, chosen + [infos[i] for i in extra], planning.weights, planning.areas)
    return plan


def _criterion_of(rig: RigModel, infos: list[FrameInformation], idx: list[int], g: "_Greedy") -> tuple[float, Array]:
    info = _prior(rig)
    for i in idx:
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
    r2 = g.ratios_sq(np.linalg.inv(info))
    return float(g.criterion(r2)), r2


def _prune(rig: RigModel, cands: list[Candidate], infos: list[FrameInformation], t: Targets,
           weights: dict[str, Array], fixed: list[int], chosen: list[int]) -> list[int]:
    """Drop chosen frames (last chosen first) whose removal leaves the criterion within 5e-4 (a
    target's σ² by 0.05 %) of the full choice's and the capture one the solver accepts."""
    g = _Greedy(rig, t, weights)
    keep = list(chosen)
    f_all, _ = _criterion_of(rig, infos, fixed + keep, g)
    for i in reversed(chosen):
        trial = [j for j in keep if j != i]
        if not _structurally_complete([cands[j] for j in fixed + trial], rig.camera_ids):
            continue
        f, _ = _criterion_of(rig, infos, fixed + trial, g)
        if f <= f_all + 5e-4:
            keep = trial
    return keep


def _order(cands: list[Candidate], chosen: list[int], motion: MotionProfile,
           start: tuple[float, float] = (0.0, 0.0)) -> list[int]:
    """Visit order of the chosen frames: the given order or nearest neighbour in move time from
    ``start``, whichever is shorter, then 2-opt (reverse any stretch that shortens the motion time) until no reversal helps."""
    given = list(chosen)
    left, order, here = list(chosen), [], start
    while left:
        nxt = min(left, key=lambda i: (motion.move_time_s(here, cands[i].reading_deg), i))
        left.remove(nxt)
        order.append(nxt)
        here = cands[nxt].reading_deg

    def total(seq: list[int]) -> float:
        return motion.sequence_time_s([cands[i].reading_deg for i in seq], start)

    if total(given) < total(order):
        order = given
    best = total(order)
    for _ in range(20):
        improved = False
        for a in range(len(order) - 1):
            for b in range(a + 2, len(order) + 1):
                trial = order[:a] + order[a:b][::-1] + order[b:]
                tt = total(trial)
                if tt < best - 1e-9:
                    order, best, improved = trial, tt, True
        if not improved:
            break
    return order


def _insertion_times(motion: MotionProfile, tour: Array, readings: Array) -> tuple[Array, Array]:
    """Extra motion time (s) of inserting each of ``readings`` (n, 2) where it costs least in ``tour``
    ((p, 2), from the start pose), and after which tour entry."""
    legs = np.r_[motion.move_times_s(tour[:-1], tour[1:]).diagonal() if len(tour) > 1 else np.zeros(0), 0.0]
    into = motion.move_times_s(tour, readings)
    out_of = np.vstack([motion.move_times_s(readings, tour[1:]).T, np.zeros((1, len(readings)))])
    extra = into + out_of - legs[:, None]
    pos = np.argmin(extra, axis=0)
    return extra[pos, np.arange(len(readings))], pos


MET_RATIO_SQ = 1.0005 ** 2
"""A target counts as met when σ ≤ 1.0005 target (the shortfall's tolerance)."""


def _exchange(rig: RigModel, cands: list[Candidate], infos: list[FrameInformation], t: Targets,
              weights: dict[str, Array], motion: MotionProfile, fixed: list[int], order: list[int],
              start: tuple[float, float] = (0.0, 0.0), max_rounds: int = 40) -> list[int]:
    """Local search on a plan that meets its targets: replace one chosen frame, or two, by one
    candidate (inserted where it lengthens the tour least) whenever every target stays met and
    the motion time drops; re-order (2-opt) after each exchange. The greedy's per-second choice
    takes cheap frames early that a single well-placed frame later makes redundant; this undoes that.
    A plan that does not meet its targets is returned as it is."""
    g = _Greedy(rig, t, weights)
    prior = _prior(rig)
    fixed_set = set(fixed)
    pool = np.array([i for i, c in enumerate(cands) if c.kind == "turntable" and i not in fixed_set])
    by_index: dict[tuple[int, ...], list[int]] = {}
    for i in pool:
        by_index.setdefault(tuple(infos[i].index), []).append(int(i))
    groups = [(np.array(k), np.stack([infos[i].block for i in v]), np.array(v)) for k, v in by_index.items()]
    reading = np.array([c.reading_deg if c.reading_deg is not None else start for c in cands], dtype=float)

    def info_of(idx: list[int]) -> Array:
        info = prior.copy()
        for i in idx:
            info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
        return info

    def met(idx: list[int]) -> bool:
        return bool(np.all(g.ratios_sq(np.linalg.inv(info_of(idx))) <= MET_RATIO_SQ))

    def seq_time(seq: list[int]) -> float:
        return motion.sequence_time_s([cands[i].reading_deg for i in seq], start)

    if not met(fixed + order):
        return order
    best_time = seq_time(order)
    for _ in range(max_rounds):
        info_all = info_of(fixed + order)
        best = None
        drops = [(i,) for i in order] + list(zip(order, order[1:]))  # one frame, or two taken one after the other
        for drop in drops:
            rest = [i for i in order if i not in drop]
            info = info_all.copy()
            for i in drop:
                info[np.ix_(infos[i].index, infos[i].index)] -= infos[i].block
            cov = np.linalg.inv(info)
            tour = np.array([start] + [cands[i].reading_deg for i in rest], dtype=float)
            base = seq_time(rest)
            if base >= best_time - 1e-6:
                continue
            bar = best_time if best is None else best[0]
            for index, blocks, ids in groups:
                extra, pos = _insertion_times(motion, tour, reading[ids])
                # only candidates not in the plan that would shorten it are worth the covariance update
                try_ = ~np.isin(ids, rest) & (base + extra < bar - 1e-6)
                if not try_.any():
                    continue
                ok = np.all(g.after(cov, index, blocks[try_]) <= MET_RATIO_SQ, axis=1)
                for k in np.nonzero(try_)[0][ok][np.argsort(extra[try_][ok])]:
                    trial = rest[:pos[k]] + [int(ids[k])] + rest[pos[k]:]
                    if _structurally_complete([cands[i] for i in fixed + trial], rig.camera_ids):
                        best, bar = (base + extra[k], trial), base + extra[k]
                        break
        if best is None:
            break
        order = _order(cands, best[1], motion, start)
        best_time = seq_time(order)
    return order


def _trajectory(rig: RigModel, cands: list[Candidate], infos: list[FrameInformation], t: Targets,
                weights: dict[str, Array], motion: MotionProfile, fixed: list[int], order: list[int],
                start: tuple[float, float] = (0.0, 0.0)) -> list[PlannedPose]:
    """The planned poses in capture order, each with the bound (worst σ / target) once it is taken."""
    g = _Greedy(rig, t, weights)
    info = _prior(rig)
    for i in fixed:
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
    here, out = start, []
    for i in order:
        info[np.ix_(infos[i].index, infos[i].index)] += infos[i].block
        ratios = np.sqrt(np.maximum(g.ratios_sq(np.linalg.inv(info)), 0))
        w = int(np.argmax(ratios))
        c = cands[i]
        out.append(PlannedPose(c.camera_id, c.kind, c.reading_deg, motion.move_time_s(here, c.reading_deg),
                               float(ratios[w]), g.target_names[w], c))
        here = c.reading_deg
    return out


def _shortfall(p: Prediction, t: Targets, tolerance: float = 1.0005) -> list[str]:
    """Every target the prediction misses, with both figures."""
    out = []
    ext = set(range(len(p.sigma))) - {k * CAMERA_BLOCK + j for k in range(len(p.camera_ids)) for j in range(N_INTR)}
    for i in sorted(ext):
        if not p.sigma[i] <= t.extrinsic[i] * tolerance:
            rot = "rotation" in p.names[i]
            f = np.degrees if rot else (lambda v: v)
            unit = "°" if rot else " mm"
            out.append(f"{p.names[i]}: predicted σ {f(p.sigma[i]):.4g}{unit}, target {f(t.extrinsic[i]):.4g}{unit}")
    for c in p.camera_ids:
        if not p.projection_px[c] <= t.projection_px[c] * tolerance:
            out.append(f"{c}.projection: predicted σ {p.projection_px[c]:.4g} px over the observed area, "
                       f"target {t.projection_px[c]:.4g} px")
    return out


def capture_order(plan: InfoPlan) -> list[tuple[str, str, float, float]]:
    """(frame id, camera, main, aux) of the plan's turntable frames in capture order; ids
    ``<camera>-tt-NN`` numbered per camera in that order (a re-plan of the same station gives the same ids)."""
    count: dict[str, int] = {}
    out = []
    for p in plan.poses:
        if p.kind != "turntable":
            continue
        count[p.camera_id] = count.get(p.camera_id, 0) + 1
        out.append((f"{p.camera_id}-tt-{count[p.camera_id]:02d}", p.camera_id, *p.reading_deg))
    return out


__all__ = ["MotionProfile", "PlannerStation", "Candidate", "Targets", "InfoPlan", "Planning", "Prediction",
           "FreeFrameRequest", "prepare", "plan_capture", "default_targets", "capture_order", "predict",
           "frame_information", "turntable_candidates", "free_candidates", "typical_free_frames", "today_readings"]
