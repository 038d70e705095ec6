"""What the calibration's covariance says, and the sidecar ``covariance.json`` that carries it.

* ``covariance_document``: from a joint solution, the full covariance of every reported parameter
  (per camera fx, fy, cx, cy, k1, k2, p1, p2, k3, C_k^b's small rotation about the body axes X_b,
  Y_b, Z_b, r_bk^b; C_t^w's small rotation about the world axes, r_wt^w; the axes'
  non-orthogonality when estimated), in px, unitless, degrees and mm, and per camera the
  projection uncertainty over the image. The per-frame nuisance parameters (free-frame board
  poses, turntable reading corrections) are marginalised out: the block of the full covariance
  is exactly the marginal covariance of the parameters it keeps.
* ``load_covariance``: the sidecar back, with per camera the 6x6 covariance of (rotation about the
  body axes, position in the body) and the cross-camera blocks, for navigation.
* ``projection_uncertainty`` (mrcal's idea, http://mrcal.secretsauce.net/uncertainty.html): the
  1σ, in px, of where a point at a given depth projects, on a grid over the image, and the
  valid-intrinsics region where it stays under a threshold. The point is held fixed in a frame
  the calibration does not move with the intrinsics: the body frame for the station (the point
  is C_k^b, r_bk^b away from the camera, all estimated with the intrinsics), the mean of the
  board frames for a plain camera (mrcal's "mean frames" reference). So a shift of cx that a
  rotation of the camera compensates is not counted as projection uncertainty. Reported is the
  worst-direction 1σ: the square root of the larger eigenvalue of the 2x2 covariance of q.

Format: docs/FORMATS.md, "covariance.json".
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from solver.model import CAMERA_BLOCK, INTRINSIC_NAMES, distort_project, rodrigues

COVARIANCE_FORMAT = "mfns-covariance/1"
GRID = (16, 13)
"""Projection-uncertainty grid: columns x rows of sample points over the image, edges included."""
DEFAULT_THRESHOLD_PX = 0.1
"""Valid-intrinsics region of the station's cameras: projection 1σ at most this, px."""

Array = NDArray[np.float64]
_INTRINSIC_UNITS = ("px", "px", "px", "px", "1", "1", "1", "1", "1")


class CovarianceError(ValueError):
    """A covariance sidecar that cannot be used; the message names the file and what is wrong."""


# --- projection uncertainty ------------------------------------------------------------------

@dataclass
class ProjectionUncertainty:
    """Worst-direction 1σ (px) of the projection of a point at ``distance_mm`` (camera depth Z, mm)
    seen at each grid pixel; ``valid``: σ <= ``threshold_px``; ``observed``: inside a board seen."""

    distance_mm: float
    threshold_px: float
    grid_x_px: Array        # (columns,)
    grid_y_px: Array        # (rows,)
    sigma_px: Array         # (rows, columns)
    observed: NDArray[np.bool_]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.sigma_px <= self.threshold_px

    def summary(self) -> dict[str, float | None]:
        obs = self.sigma_px[self.observed]
        return {"distance_mm": self.distance_mm, "threshold_px": self.threshold_px,
                "valid_fraction": float(self.valid.mean()),
                "median_observed_px": float(np.median(obs)) if obs.size else None,
                "max_observed_px": float(obs.max()) if obs.size else None,
                "max_px": float(self.sigma_px.max())}

    def to_json(self) -> dict[str, Any]:
        return {**self.summary(), "grid_x_px": self.grid_x_px.tolist(), "grid_y_px": self.grid_y_px.tolist(),
                "sigma_px": np.round(self.sigma_px, 6).tolist(), "valid": self.valid.tolist(),
                "observed": self.observed.tolist()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "ProjectionUncertainty":
        return cls(float(data["distance_mm"]), float(data["threshold_px"]), np.asarray(data["grid_x_px"], float),
                   np.asarray(data["grid_y_px"], float), np.asarray(data["sigma_px"], float),
                   np.asarray(data["observed"], bool))


def image_grid(width: int, height: int, grid: tuple[int, int] = GRID) -> tuple[Array, Array, Array]:
    """Grid pixel centres: x (columns,), y (rows,) and all points (rows·columns, 2), row-major."""
    gx = np.linspace(0.0, width - 1.0, grid[0])
    gy = np.linspace(0.0, height - 1.0, grid[1])
    X, Y = np.meshgrid(gx, gy)
    return gx, gy, np.column_stack([X.ravel(), Y.ravel()])


def observed_mask(points_px: Array, hulls: Sequence[Array]) -> NDArray[np.bool_]:
    """Which points (N, 2) px lie inside at least one board outline: the convex hull (cv2.convexHull)
    of each (M, 2) set of corners; a point is inside when no hull edge has it on its outer side."""
    pts = np.asarray(points_px, float)
    inside = np.zeros(len(pts), dtype=bool)
    for corners in hulls:
        hull = cv2.convexHull(np.asarray(corners, np.float32).reshape(-1, 1, 2)).reshape(-1, 2).astype(float)
        if len(hull) < 3:
            continue
        edges = np.roll(hull, -1, axis=0) - hull                          # (H, 2)
        rel = pts[:, None, :] - hull[None, :, :]                          # (N, H, 2)
        cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
        orient = np.sign(edges[0, 0] * (hull[2, 1] - hull[0, 1]) - edges[0, 1] * (hull[2, 0] - hull[0, 0])) or 1.0
        inside |= np.all(cross * orient >= 0, axis=1)
    return inside


def rays(intrinsics: Array, points_px: Array, iterations: int = 20) -> Array:
    """Undistorted normalised image coordinates (N, 2) of pixels under intrinsics (9,): OpenCV's
    undistortPoints, then Newton steps on the distortion model until it reprojects to the pixel."""
    fx, fy, cx, cy = intrinsics[:4]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    q = np.asarray(points_px, np.float64).reshape(-1, 2)
    xn = cv2.undistortPoints(q.reshape(-1, 1, 2), K, np.asarray(intrinsics[4:9], float)).reshape(-1, 2)
    intr = np.broadcast_to(np.asarray(intrinsics, float), (len(q), 9))

    def proj(v: Array) -> Array:
        return distort_project(np.column_stack([v, np.ones(len(v))]), intr)

    h = 1e-7
    for _ in range(iterations):
        e = proj(xn) - q
        if np.max(np.abs(e)) < 1e-9:
            break
        Jx = (proj(xn + [h, 0.0]) - proj(xn - [h, 0.0])) / (2 * h)
        Jy = (proj(xn + [0.0, h]) - proj(xn - [0.0, h])) / (2 * h)
        J = np.stack([Jx, Jy], axis=2)                              # (N, 2, 2)
        xn = xn - np.linalg.solve(J, e[..., None])[..., 0]
    return xn


def worst_direction_sigma(J: Array, cov: Array) -> Array:
    """Per point, sqrt of the larger eigenvalue of J_i Σ J_iᵀ; J (N, 2, P), Σ (P, P)."""
    C = np.einsum("nip,pq,njq->nij", J, cov, J)
    a, b, c = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    return np.sqrt(np.maximum(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b), 0.0))


def numeric_jacobian(fun: Callable[[Array], Array], theta: Array, steps: Array) -> Array:
    """Central-difference Jacobian (N, 2, P) of fun: (P,) -> (N, 2)."""
    cols = []
    for p in range(len(theta)):
        d = np.zeros_like(theta)
        d[p] = steps[p]
        cols.append((fun(theta + d) - fun(theta - d)) / (2.0 * steps[p]))
    return np.stack(cols, axis=2)


def body_frame_projection_uncertainty(block: Array, cov: Array, C_k_b0: Array, width: int, height: int,
                                      distance_mm: float, hulls: Sequence[Array],
                                      threshold_px: float = DEFAULT_THRESHOLD_PX,
                                      grid: tuple[int, int] = GRID) -> ProjectionUncertainty:
    """Projection 1σ of a station camera: a point fixed in the body frame, through the camera's 15
    parameters ``block`` (fx..k3 px/unitless, ρ rad about the body axes with C_k^b = exp([ρ]x) C_k^b0,
    r_bk^b mm) under their 15x15 covariance ``cov`` (same units)."""
    gx, gy, q = image_grid(width, height, grid)
    xn = rays(block[:9], q)
    p_cam = np.column_stack([xn * distance_mm, np.full(len(q), distance_mm)])
    C0 = rodrigues(block[9:12]) @ C_k_b0
    p_body = p_cam @ C0.T + block[12:15]

    def project(theta: Array) -> Array:
        C = rodrigues(theta[9:12]) @ C_k_b0
        return distort_project((p_body - theta[12:15]) @ C, np.broadcast_to(theta[:9], (len(q), 9)))

    steps = np.r_[1e-3 * np.ones(4), 1e-6 * np.ones(5), 1e-7 * np.ones(3), 1e-4 * np.ones(3)]
    sigma = worst_direction_sigma(numeric_jacobian(project, block, steps), cov)
    return ProjectionUncertainty(float(distance_mm), float(threshold_px), gx, gy, sigma.reshape(grid[1], grid[0]),
                                 observed_mask(q, hulls).reshape(grid[1], grid[0]))


def mean_frames_projection_uncertainty(intrinsics: Array, rvecs: Sequence[Array], tvecs: Sequence[Array],
                                       cov: Array, width: int, height: int, distance_mm: float,
                                       hulls: Sequence[Array], threshold_px: float = DEFAULT_THRESHOLD_PX,
                                       grid: tuple[int, int] = GRID) -> ProjectionUncertainty:
    """Projection 1σ of a plain camera (mrcal's mean-frames reference): the point is carried into each
    board frame, back through the perturbed board poses, averaged, and projected with the perturbed
    intrinsics. ``cov`` is the covariance of (9 intrinsics, then rvec rad, tvec mm of each view)."""
    gx, gy, q = image_grid(width, height, grid)
    V = len(rvecs)
    xn = rays(intrinsics, q)
    p_cam = np.column_stack([xn * distance_mm, np.full(len(q), distance_mm)])
    R = rodrigues(np.asarray(rvecs, float))
    t = np.asarray(tvecs, float)
    p_boards = np.einsum("vji,nvj->vni", R, p_cam[:, None, :] - t[None, :, :])   # (V, N, 3): R_iᵀ (p - t_i)

    def project(theta: Array) -> Array:
        poses = theta[9:].reshape(V, 6)
        Rp = rodrigues(poses[:, :3])
        p = np.einsum("vij,vnj->ni", Rp, p_boards) / V + poses[:, 3:].mean(axis=0)
        return distort_project(p, np.broadcast_to(theta[:9], (len(q), 9)))

    theta = np.r_[intrinsics, np.column_stack([np.asarray(rvecs, float), t]).ravel()]
    steps = np.r_[1e-3 * np.ones(4), 1e-6 * np.ones(5), np.tile(np.r_[1e-7 * np.ones(3), 1e-4 * np.ones(3)], V)]
    sigma = worst_direction_sigma(numeric_jacobian(project, theta, steps), cov)
    return ProjectionUncertainty(float(distance_mm), float(threshold_px), gx, gy, sigma.reshape(grid[1], grid[0]),
                                 observed_mask(q, hulls).reshape(grid[1], grid[0]))


# --- the sidecar ----------------------------------------------------------------------------

def reported_parameters(layout: Any) -> tuple[list[int], list[str], list[str], Array]:
    """Indices into the joint parameter vector, names, units and the factor from the solver's units
    (rad) to the sidecar's (deg) of every reported (non-nuisance) parameter."""
    idx, names, units, scale = [], [], [], []
    deg = 180.0 / np.pi
    for k, c in enumerate(layout.camera_ids):
        o = layout.camera_offset(k)
        for n, (name, unit) in enumerate(zip(INTRINSIC_NAMES, _INTRINSIC_UNITS)):
            idx.append(o + n), names.append(f"{c}.{name}"), units.append(unit), scale.append(1.0)
        for n, axis in enumerate(("X_b", "Y_b", "Z_b")):
            idx.append(o + 9 + n), names.append(f"{c}.C_k^b.{axis}"), units.append("deg"), scale.append(deg)
        for n, axis in enumerate("xyz"):
            idx.append(o + 12 + n), names.append(f"{c}.r_bk^b.{axis}"), units.append("mm"), scale.append(1.0)
    ot = layout.o_turntable
    for n, axis in enumerate(("X_w", "Y_w", "Z_w")):
        idx.append(ot + n), names.append(f"C_t^w.{axis}"), units.append("deg"), scale.append(deg)
    for n, axis in enumerate("xyz"):
        idx.append(ot + 3 + n), names.append(f"r_wt^w.{axis}"), units.append("mm"), scale.append(1.0)
    if layout.options.estimate_nonorthogonality:
        idx.append(layout.o_nonorth), names.append("axis_nonorthogonality"), units.append("deg"), scale.append(1.0)
    return idx, names, units, np.asarray(scale)


def median_depth_mm(layout: Any, x: Array, camera: int) -> float:
    """Median depth (camera Z, mm) of the corners a camera observed: the distance the projection
    uncertainty is evaluated at by default."""
    R, t = layout.world_to_camera(x)
    f = layout.corner_frame
    z = np.einsum("nj,nj->n", R[f, 2, :], layout.object_points) + t[f, 2]
    return float(np.median(z[layout.corner_camera == camera]))


def joint_projection_uncertainty(solution: Any, image_sizes: dict[str, tuple[int, int]],
                                 distance_mm: float | None = None,
                                 threshold_px: float = DEFAULT_THRESHOLD_PX) -> dict[str, ProjectionUncertainty]:
    """Per camera of a joint solution, the projection 1σ over the image (body-frame reference)."""
    lay, x, cov = solution.layout, solution.x, solution.covariance
    out = {}
    for k, c in enumerate(lay.camera_ids):
        o = lay.camera_offset(k)
        sl = slice(o, o + CAMERA_BLOCK)
        hulls = [f.image_points for f in lay.frames if f.camera_id == c]
        d = distance_mm if distance_mm is not None else median_depth_mm(lay, x, k)
        w, h = image_sizes[c]
        out[c] = body_frame_projection_uncertainty(x[sl], cov[sl, sl], lay.C_k_b0[c], w, h, d, hulls, threshold_px)
    return out


def covariance_document(solution: Any, image_sizes: dict[str, tuple[int, int]], *,
                        distance_mm: float | None = None, threshold_px: float = DEFAULT_THRESHOLD_PX,
                        sigma_scale: float = 1.0, budget_inputs: dict[str, float | None] | None = None
                        ) -> dict[str, Any]:
    """The sidecar of a joint solution (docs/FORMATS.md): reported parameters' full covariance in
    px, unitless, deg, mm, and per camera the projection uncertainty. ``sigma_scale`` multiplies
    every σ (the covariance by its square) when the solve inflated σ (reported as such)."""
    idx, names, units, scale = reported_parameters(solution.layout)
    cov = solution.covariance[np.ix_(idx, idx)] * np.outer(scale, scale) * sigma_scale ** 2
    cov = 0.5 * (cov + cov.T)
    formal = getattr(solution, "covariance_formal", None)
    formal = solution.covariance if formal is None else formal
    check = getattr(solution, "systematic", None)
    proj = joint_projection_uncertainty(solution, image_sizes, distance_mm, threshold_px)
    if sigma_scale != 1.0:
        for p in proj.values():
            p.sigma_px = p.sigma_px * sigma_scale
    return {
        "format": COVARIANCE_FORMAT,
        "method": "joint",
        "corner_sigma_px": float(solution.sigma_px),
        "corner_sigma_px_per_camera": {c: float(v) for c, v in
                                       (getattr(solution, "sigma_px_per_camera", None) or {}).items()},
        "sigma_scale": float(sigma_scale),
        "cameras": list(solution.layout.camera_ids),
        "parameters": [{"name": n, "unit": u} for n, u in zip(names, units)],
        "covariance": cov.tolist(),
        "sigma_formal": (np.sqrt(np.clip(np.diag(formal)[idx], 0.0, None)) * scale).tolist(),
        "systematic_check": None if check is None else check.to_json(),
        "projection_uncertainty": {c: p.to_json() for c, p in proj.items()},
        "budget": uncertainty_budget(solution, **(budget_inputs or {})),
    }


# --- the uncertainty budget ------------------------------------------------------------------

ASSUMED_BOARD_SCALE_PPM = 100.0
"""Board scale 1σ (relative, ppm) assumed when no certificate gives it: a printed and mounted board."""
ASSUMED_GAUGE_SIGMA_MM = 0.05
"""1σ of the gauge (the turntable's mount height h or the caliper value) when the dataset gives none."""
COVERAGE_K = 2.0
BUDGET_SOURCES = ("corner_noise", "turntable_readings", "corner_correlated", "board_scale", "board_flatness", "gauge_h")


def uncertainty_budget(solution: Any, *, board_scale_ppm: float | None = None, gauge_sigma_mm: float | None = None,
                       board_flatness_mm: float | None = None) -> dict[str, Any]:
    """Expanded uncertainty U = k·u (k = 2) of every reported parameter, by linear propagation, with
    its budget (1σ per source, in the parameter's unit; null where a source was not evaluated):

    * ``corner_noise`` and ``turntable_readings``: the solve's formal covariance (independent corner
      errors) split exactly into the part from the corner rows and the part from the reading priors
      (Σ = Σ Jcᵀ Jc Σ + Σ Jpᵀ Jp Σ; the prior rows are δ/σ_reading, so the second is
      Σ_·R Σ_R· / σ_reading²);
    * ``corner_correlated``: what the solve's systematic check (solver.joint.systematic_check: the
      frames disagree beyond the formal σ) added, √(σ² - σ_formal²); 0 where it inflated nothing,
      null when no check ran;
    * ``board_scale``: a relative scale error ε of the board scales every length the images fix,
      r_wt^w and r_bk^b + h·Z_b (the gauge holds h), and nothing else: δr_bk^b = ε (r_bk^b + h Z_b);
    * ``gauge_h``: an error δh of the gauge moves every r_bk^b by -δh along Z_b (the images fix only
      r_tb^b + r_bk^b);
    * ``board_flatness``: not evaluated (the solver models a flat board): null, and said so.

    ``board_scale_ppm`` and ``gauge_sigma_mm`` from the board's certificate and the station when
    given, else the assumed values above, marked ``assumed``.
    """
    lay, x = solution.layout, solution.x
    reported = solution.covariance
    cov = getattr(solution, "covariance_formal", None)
    checked = cov is not None and getattr(solution, "systematic", None) is not None
    cov = reported if cov is None else cov
    idx, names, units, scale = reported_parameters(lay)
    u_corr = np.sqrt(np.clip(np.diag(reported)[idx] - np.diag(cov)[idx], 0, None)) * scale
    R = np.arange(lay.o_readings, lay.o_free)
    s_r = lay.options.reading_sigma_arcsec
    C_iR = cov[np.ix_(idx, R)]
    var_read = np.einsum("ij,ij->i", C_iR, C_iR) / s_r**2 if len(R) else np.zeros(len(idx))
    var_total = np.diag(cov)[idx]
    u_corner = np.sqrt(np.clip(var_total - var_read, 0, None)) * scale
    u_read = np.sqrt(np.clip(var_read, 0, None)) * scale
    eps = (board_scale_ppm if board_scale_ppm is not None else ASSUMED_BOARD_SCALE_PPM) * 1e-6
    s_h = gauge_sigma_mm if gauge_sigma_mm is not None else ASSUMED_GAUGE_SIGMA_MM
    h = lay.mount_height(x)
    d_scale = np.zeros(lay.size)
    d_gauge = np.zeros(lay.size)
    for k in range(len(lay.camera_ids)):
        o = lay.camera_offset(k) + 12
        d_scale[o:o + 3] = lay.r_bk_b(x, k) + np.array([0.0, 0.0, h])
        d_gauge[o + 2] = -1.0
    d_scale[lay.o_turntable + 3:lay.o_turntable + 6] = lay.r_wt_w(x)
    u_scale = np.abs(d_scale[idx]) * eps * scale
    u_gauge = np.abs(d_gauge[idx]) * s_h * scale
    rows = []
    for n, (name, unit) in enumerate(zip(names, units)):
        parts = {"corner_noise": float(u_corner[n]), "turntable_readings": float(u_read[n]),
                 "corner_correlated": float(u_corr[n]) if checked else None,
                 "board_scale": float(u_scale[n]), "board_flatness": None, "gauge_h": float(u_gauge[n])}
        u = float(np.sqrt(sum(v * v for v in parts.values() if v is not None)))
        rows.append({"name": name, "unit": unit, "u": u, "U": COVERAGE_K * u, "budget": parts})
    return {
        "k": COVERAGE_K,
        "inputs": {
            "corner_sigma_px": float(solution.sigma_px),
            "turntable_reading_sigma_arcsec": float(s_r),
            "board_scale_ppm": eps * 1e6,
            "board_scale_source": "certificate" if board_scale_ppm is not None else "assumed",
            "board_flatness_mm": board_flatness_mm,
            "board_flatness_source": "not evaluated: the solver models a flat board",
            "gauge_sigma_mm": float(s_h),
            "gauge_source": "given" if gauge_sigma_mm is not None else "assumed",
        },
        "parameters": rows,
    }


def write_covariance(path: str | os.PathLike[str], document: dict[str, Any]) -> Path:
    """Write the sidecar atomically (via solver.dataset.write_atomic); returns its path."""
    from solver.dataset import write_atomic

    p = Path(path)
    write_atomic(p, (json.dumps(document, allow_nan=False) + "\n").encode())
    return p


def write_covariance_beside(folder: str | os.PathLike[str], result: Any,
                            image_sizes: dict[str, tuple[int, int]]) -> Path | None:
    """Write ``covariance.json`` into ``folder`` for a freshly solved joint result (its solution is
    attached by solver.pipeline.solve_dataset); None, and nothing written, for a result without one
    (method=paper estimates no covariance). The budget's gauge σ comes from the result's gauge
    (``sigma_mm``, when the dataset gives one)."""
    solution = getattr(result, "_solution", None)
    if solution is None:
        return None
    gauge_extra = getattr(result.gauge, "model_extra", None) or {}
    inputs = {"gauge_sigma_mm": gauge_extra.get("sigma_mm")}
    return write_covariance(Path(folder) / "covariance.json",
                            covariance_document(solution, image_sizes, budget_inputs=inputs))


@dataclass
class Covariance:
    """The sidecar, read back. ``matrix`` in the units of ``units`` (px, 1, deg, mm)."""

    names: list[str]
    units: list[str]
    matrix: Array
    cameras: list[str]
    corner_sigma_px: float
    projection: dict[str, ProjectionUncertainty]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise CovarianceError(f"no parameter {name!r} in the covariance; it has {len(self.names)}") from None

    def block(self, names_a: Sequence[str], names_b: Sequence[str] | None = None) -> Array:
        ia = [self.index(n) for n in names_a]
        ib = ia if names_b is None else [self.index(n) for n in names_b]
        return self.matrix[np.ix_(ia, ib)]

    @staticmethod
    def pose_names(camera: str) -> list[str]:
        """The six pose parameters of a camera: rotation about X_b, Y_b, Z_b (deg), then r_bk^b (mm)."""
        return [f"{camera}.C_k^b.{a}" for a in ("X_b", "Y_b", "Z_b")] + [f"{camera}.r_bk^b.{a}" for a in "xyz"]

    def camera_pose(self, camera: str, angles: str = "deg") -> Array:
        """6x6 covariance of (rotation of C_k^b about the body axes, r_bk^b); angles ``deg`` or ``rad``."""
        return self.cross(camera, camera, angles)

    def cross(self, camera_a: str, camera_b: str, angles: str = "deg") -> Array:
        """6x6 covariance between camera a's pose and camera b's (rows a, columns b)."""
        C = self.block(self.pose_names(camera_a), self.pose_names(camera_b))
        if angles == "rad":
            s = np.r_[np.full(3, np.pi / 180.0), np.ones(3)]
            C = C * np.outer(s, s)
        elif angles != "deg":
            raise ValueError("angles must be 'deg' or 'rad'")
        return C

    def poses(self, angles: str = "deg") -> Array:
        """(6K, 6K): every camera's pose, in ``cameras`` order, with the cross-camera blocks."""
        return np.block([[self.cross(a, b, angles) for b in self.cameras] for a in self.cameras])

    def camera_block(self, camera: str) -> Array:
        """15x15: fx, fy, cx, cy, k1, k2, p1, p2, k3, rotation about X_b, Y_b, Z_b (deg), r_bk^b (mm)."""
        return self.block([f"{camera}.{n}" for n in INTRINSIC_NAMES] + self.pose_names(camera))

    def sigma(self, name: str) -> float:
        return float(np.sqrt(max(self.matrix[self.index(name), self.index(name)], 0.0)))


def parse_covariance(data: Any, source: str = "covariance.json") -> Covariance:
    """Validate a parsed sidecar: format, a square symmetric matrix that matches the names, finite."""
    if not isinstance(data, dict) or data.get("format") != COVARIANCE_FORMAT:
        raise CovarianceError(f"{source}: not a {COVARIANCE_FORMAT} document")
    try:
        params = data["parameters"]
        names = [str(p["name"]) for p in params]
        units = [str(p["unit"]) for p in params]
        M = np.asarray(data["covariance"], dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise CovarianceError(f"{source}: parameters or covariance malformed: {exc}") from None
    if M.shape != (len(names), len(names)):
        raise CovarianceError(f"{source}: covariance is {M.shape}, {len(names)} parameters are named")
    if not np.isfinite(M).all() or not np.allclose(M, M.T, rtol=1e-9, atol=1e-15) or (np.diag(M) < 0).any():
        raise CovarianceError(f"{source}: covariance must be finite, symmetric, with a non-negative diagonal")
    proj = {c: ProjectionUncertainty.from_json(p) for c, p in (data.get("projection_uncertainty") or {}).items()}
    return Covariance(names, units, M, list(data.get("cameras", [])), float(data.get("corner_sigma_px", np.nan)), proj)


def load_covariance(path: str | os.PathLike[str]) -> Covariance:
    """Read covariance.json (docs/FORMATS.md); CovarianceError names the file."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CovarianceError(f"{p}: cannot read: {exc}") from None
    return parse_covariance(data, str(p))


__all__ = ["COVARIANCE_FORMAT", "Covariance", "CovarianceError", "ProjectionUncertainty", "covariance_document",
           "load_covariance", "mean_frames_projection_uncertainty", "body_frame_projection_uncertainty",
           "write_covariance"]
