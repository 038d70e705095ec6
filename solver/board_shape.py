"""A plain camera's intrinsics re-solved with the board's non-flatness and each view's own corner noise.

``refine_intrinsics`` starts from Zhang's solution (solver/intrinsics.py, OpenCV) and solves again,
by Levenberg-Marquardt on the analytic Jacobian of ``cv2.projectPoints``, for the intrinsics, every
view's board pose and, optionally, the board's shape: mrcal's two-parameter deformation, an
axis-aligned paraboloid

    Z(x, y) = s_x (1 - u²) + s_y (1 - v²),   u, v = the corner's x, y mapped to [-1, 1] over the board,

in mm along the board frame's +Z (the object points' frame): s_x, s_y are the sag at the board's
centre, 0 at its edges. With ``per_view_noise`` every view's residuals are weighted by that view's
own corner σ, estimated from its residuals with its own degrees of freedom (2 N_v minus its 6 pose
parameters minus its share of the shared ones), and the solve is repeated until the weights settle
(a view a worse detection or a blurred image hurts gets less say, and σ is not the mean of unequal
views). The covariance is (Jᵀ W J)⁻¹ times the weighted residuals' variance factor χ² / (2N - P).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

SHARED_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "sag_x", "sag_y")
"""The first 11 rows and columns of ``RefinedIntrinsics.covariance``, then 6 per view."""
WEIGHT_ITERATIONS = 3


@dataclass
class BoardExtent:
    """The board's corner extent in its own frame, mm: the sag basis is 0 on this rectangle's edges."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @classmethod
    def of(cls, object_points: list[np.ndarray]) -> "BoardExtent":
        pts = np.vstack([np.asarray(p, float).reshape(-1, 3) for p in object_points])
        return cls(float(pts[:, 0].min()), float(pts[:, 0].max()), float(pts[:, 1].min()), float(pts[:, 1].max()))

    def basis(self, obj: np.ndarray) -> np.ndarray:
        """(N, 2): 1 - u², 1 - v² of each corner, the Z (mm) per mm of s_x and of s_y."""
        u = 2.0 * (obj[:, 0] - self.x_min) / max(self.x_max - self.x_min, 1e-12) - 1.0
        v = 2.0 * (obj[:, 1] - self.y_min) / max(self.y_max - self.y_min, 1e-12) - 1.0
        return np.column_stack([1.0 - u * u, 1.0 - v * v])


def warp(obj: np.ndarray, sag_mm: np.ndarray, extent: BoardExtent) -> np.ndarray:
    """Object points (N, 3) mm with the board's sag added along +Z."""
    out = np.array(obj, dtype=np.float64, copy=True)
    out[:, 2] += extent.basis(out) @ np.asarray(sag_mm, float)
    return out


@dataclass
class RefinedIntrinsics:
    """Intrinsics, board shape and poses from ``refine_intrinsics``. Pixels in OpenCV's convention."""

    intrinsics: np.ndarray                 # (9,) fx, fy, cx, cy (px), k1, k2, p1, p2, k3
    sag_mm: np.ndarray | None              # (2,) s_x, s_y, mm along the board's +Z; None when not estimated
    rvecs: dict[str, np.ndarray]           # board-to-camera rotation vectors, rad
    tvecs: dict[str, np.ndarray]           # translations, mm
    covariance: np.ndarray                 # over (9 intrinsics, 2 sag, then per view rvec rad, tvec mm); fixed terms 0
    view_sigma_px: dict[str, float]        # per view corner 1σ per coordinate, px (all equal without per_view_noise)
    variance_factor: float                 # χ² / (2N - P) of the weighted residuals (1 when the weights are right)
    rms_px: float                          # unweighted RMS of |residual|, px
    extent: BoardExtent                    # the rectangle the sag basis is 0 on the edges of

    @property
    def sag_sigma_mm(self) -> np.ndarray | None:
        return None if self.sag_mm is None else np.sqrt(np.diag(self.covariance)[9:11])

    def intrinsics_and_poses_covariance(self) -> np.ndarray:
        """The marginal covariance of (9 intrinsics, then per view rvec, tvec): the sag rows left out."""
        keep = np.r_[0:9, 11:self.covariance.shape[0]]
        return self.covariance[np.ix_(keep, keep)]


def refine_intrinsics(views: Mapping[str, tuple[np.ndarray, np.ndarray]], K: np.ndarray, dist: np.ndarray,
                      rvecs: Mapping[str, np.ndarray], tvecs: Mapping[str, np.ndarray], *, flags: int = 0,
                      board_sag: bool = True, per_view_noise: bool = True,
                      extent: BoardExtent | None = None) -> RefinedIntrinsics:
    """Re-solve Zhang's solution (``K``, ``dist``, per view ``rvecs``, ``tvecs``) on ``views`` = {name:
    (object points (N, 3) mm on Z = 0, image points (N, 2) px)}, with the board's sag when
    ``board_sag`` and per-view weights when ``per_view_noise``. ``flags``: the OpenCV flags of the
    start (CALIB_FIX_ASPECT_RATIO, CALIB_FIX_K3, CALIB_ZERO_TANGENT_DIST are kept fixed). ``extent``:
    the board's full corner extent (default: that of the points given)."""
    names = list(views)
    objs = [np.asarray(views[n][0], np.float64).reshape(-1, 3) for n in names]
    imgs = [np.asarray(views[n][1], np.float64).reshape(-1, 2) for n in names]
    extent = extent or BoardExtent.of(objs)
    bases = [extent.basis(o) for o in objs]
    V = len(names)
    P = 11 + 6 * V
    free = np.ones(P, dtype=bool)
    if flags & cv2.CALIB_FIX_K3:
        free[8] = False
    if flags & cv2.CALIB_ZERO_TANGENT_DIST:
        free[6:8] = False
    if not board_sag:
        free[9:11] = False
    aspect = K[0, 0] / K[1, 1] if flags & cv2.CALIB_FIX_ASPECT_RATIO else None
    if aspect is not None:
        free[0] = False                           # fx = aspect · fy: fy is the parameter
    full0 = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(dist, float).ravel()[:5], 0.0, 0.0,
                  np.concatenate([np.r_[np.ravel(rvecs[n]), np.ravel(tvecs[n])] for n in names])]
    T = np.eye(P)[:, free]                        # full = fixed part + T @ free
    if aspect is not None:
        T[0, list(np.flatnonzero(free)).index(1)] = aspect
    weights = np.ones(V)

    def full_of(p: np.ndarray) -> np.ndarray:
        out = full0.copy()
        out[free] = p
        if aspect is not None:
            out[0] = aspect * out[1]
        return out

    def residuals_and_jacobian(full: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        Km = np.array([[full[0], 0.0, full[2]], [0.0, full[1], full[3]], [0.0, 0.0, 1.0]])
        res, blocks = [], []
        for v in range(V):
            rv, tv = full[11 + 6 * v:14 + 6 * v], full[14 + 6 * v:17 + 6 * v]
            obj = objs[v].copy()
            obj[:, 2] += bases[v] @ full[9:11]
            proj, jac = cv2.projectPoints(obj, rv, tv, Km, full[4:9])
            res.append(imgs[v] - proj.reshape(-1, 2))
            J = np.zeros((2 * len(obj), P))
            J[:, 0:4] = jac[:, 6:10]
            J[:, 4:9] = jac[:, 10:15]
            R = cv2.Rodrigues(rv)[0]
            dq_dz = jac[:, 3:6] @ R[:, 2]                         # d pixel / d board Z: d pixel / d t · R e_z
            J[:, 9:11] = dq_dz[:, None] * np.repeat(bases[v], 2, axis=0)
            J[:, 11 + 6 * v:17 + 6 * v] = jac[:, 0:6]
            blocks.append(J)
        return res, np.vstack(blocks)

    counts = np.array([len(o) for o in objs])
    row_view = np.repeat(np.arange(V), 2 * counts)
    p = full0[free].copy()
    for _ in range(WEIGHT_ITERATIONS if per_view_noise else 1):
        w_rows = np.sqrt(weights)[row_view]

        def fun(q: np.ndarray) -> np.ndarray:
            res, _ = residuals_and_jacobian(full_of(q))
            return -np.concatenate([r.ravel() for r in res]) * w_rows

        def jac(q: np.ndarray) -> np.ndarray:
            _, J = residuals_and_jacobian(full_of(q))
            return (J @ T) * w_rows[:, None]

        sol = least_squares(fun, p, jac=jac, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=200)
        p = sol.x
        if not per_view_noise:
            break
        res, J = residuals_and_jacobian(full_of(p))
        weights = 1.0 / _view_variances(res, J @ T, row_view, weights)
    full = full_of(p)
    res, J = residuals_and_jacobian(full)
    w_rows = np.sqrt(weights)[row_view]
    Jw = (J @ T) * w_rows[:, None]
    rw = np.concatenate([r.ravel() for r in res]) * w_rows
    dof = max(len(rw) - Jw.shape[1], 1)
    factor = float(rw @ rw / dof)
    norms = np.linalg.norm(Jw, axis=0)
    norms[norms == 0] = 1.0
    cov_free = np.linalg.inv((Jw / norms).T @ (Jw / norms)) / np.outer(norms, norms) * factor
    cov = T @ cov_free @ T.T
    r_all = np.concatenate([r.ravel() for r in res])
    return RefinedIntrinsics(
        intrinsics=full[:9].copy(), sag_mm=full[9:11].copy() if board_sag else None,
        rvecs={n: full[11 + 6 * v:14 + 6 * v].copy() for v, n in enumerate(names)},
        tvecs={n: full[14 + 6 * v:17 + 6 * v].copy() for v, n in enumerate(names)},
        covariance=0.5 * (cov + cov.T),
        view_sigma_px={n: float(np.sqrt(factor / weights[v])) for v, n in enumerate(names)},
        variance_factor=factor, rms_px=float(np.sqrt(np.mean(r_all.reshape(-1, 2) ** 2) * 2)), extent=extent)


def _view_variances(res: list[np.ndarray], J: np.ndarray, row_view: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per view corner variance px², Σ r² over the view's own degrees of freedom: its residual count
    minus the trace of its rows of the weighted hat matrix (its pose's 6 plus its share of the
    shared parameters), so a view is not credited with the scatter its own fit removed."""
    w_rows = np.sqrt(weights)[row_view]
    Jw = J * w_rows[:, None]
    norms = np.linalg.norm(Jw, axis=0)
    norms[norms == 0] = 1.0
    A_inv = np.linalg.inv((Jw / norms).T @ (Jw / norms))
    Z = Jw / norms
    leverage = np.einsum("ij,jk,ik->i", Z, A_inv, Z)
    out = np.empty(len(res))
    for v, r in enumerate(res):
        rows = row_view == v
        out[v] = float(np.sum(r ** 2) / max(rows.sum() - leverage[rows].sum(), 1.0))
    return out
