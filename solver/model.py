"""The CPC measurement model: where every board corner of every frame lands in its camera.

One vectorised function maps a parameter vector to the pixel positions of all observed
corners; the joint estimator, its covariance and the Cramér-Rao bound all use it.

Parameters (``ParameterLayout``), per CONVENTIONS.md:
- per camera k: fx, fy, cx, cy, k1, k2, p1, p2, k3 (px, unitless), then ρ_k (rad), a small
  rotation with C_k^b = exp([ρ_k]x) C_k^b,0 (so its σ is DATASET.md's ``rotation_body_deg``),
  then r_bk^b (mm);
- the turntable: τ (rad) with C_t^w = exp([τ]x) C_t^w,0, then r_wt^w (mm);
- optionally the turntable axes' non-orthogonality ε (deg): C_b^t = Rx(aux) Ry(ε) Rz(main);
- per turntable frame: corrections (δmain, δaux) in arcsec to the recorded readings, each
  under a zero-mean prior of the turntable's stated accuracy;
- per free frame: the board-to-camera pose as OpenCV rvec (rad) and tvec (mm).
The gauge is fixed per CONVENTIONS.md: h given, or h derived from the caliper value of the
body origin's world Z.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from solver.dataset import Gauge
from solver.frames import Kinematics

if TYPE_CHECKING:  # SciPy's sparse matrices load only where they are built (0.1-0.3 s of start-up)
    from scipy.sparse import csr_matrix

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
CAMERA_BLOCK = len(INTRINSIC_NAMES) + 6
ARCSEC = np.pi / (180.0 * 3600.0)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FrameObservation:
    """The corners detected in one frame, in the physical board frame."""

    frame_id: str
    camera_id: str
    kind: str
    """``turntable`` or ``free``."""
    reading_deg: tuple[float, float] | None
    """Recorded turntable readings (main, aux) for a turntable frame."""
    object_points: Array
    """(N, 3) mm, board frame."""
    image_points: Array
    """(N, 2) px."""


@dataclass(frozen=True)
class ModelOptions:
    kinematics: Kinematics = Kinematics.OUTER_AUX_X
    reading_sigma_arcsec: float = 8.0
    estimate_nonorthogonality: bool = False


# --- batched rotations -------------------------------------------------------------------

def rodrigues(v: Array) -> Array:
    """exp([v]x) for rotation vectors (..., 3) in radians; (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def rot_x(angle_rad: Array) -> Array:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    R = np.zeros(np.shape(angle_rad) + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def rot_z(angle_rad: Array) -> Array:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    R = np.zeros(np.shape(angle_rad) + (3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


def rot_y(angle_rad: float) -> Array:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def skew(v: Array) -> Array:
    """[v]x for vectors (..., 3): (..., 3, 3), so that skew(a) @ b = a × b."""
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def left_jacobian(v: Array) -> Array:
    """SO(3)'s left Jacobian J_l(v) (..., 3, 3): exp([v + dv]x) = exp([J_l(v) dv]x) exp([v]x) to first order."""
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + a * K + b * (K @ K)


def distort_project(X_cam: Array, intr: Array) -> Array:
    """OpenCV's projection of camera-frame points (N, 3) with per-point intrinsics (N, 9): (N, 2) px."""
    z = X_cam[:, 2]
    x, y = X_cam[:, 0] / z, X_cam[:, 1] / z
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=1)


def distort_project_jacobian(X_cam: Array, intr: Array) -> tuple[Array, Array, Array]:
    """``distort_project`` and its exact derivatives, per point.

    Returns the pixels (N, 2), d pixel / d intrinsics (N, 2, 9) in INTRINSIC_NAMES order, and
    d pixel / d X_cam (N, 2, 3) in px per mm of the camera-frame point.
    """
    X, Y, Z = X_cam.T
    x, y = X / Z, Y / Z
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)                  # d radial / d r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    pix = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    n = len(x)
    J_intr = np.zeros((n, 2, 9))
    J_intr[:, 0, 0], J_intr[:, 1, 1] = xd, yd
    J_intr[:, 0, 2], J_intr[:, 1, 3] = 1.0, 1.0
    r4 = r2 * r2
    for col, (gx, gy) in zip((4, 5, 8), ((x * r2, y * r2), (x * r4, y * r4), (x * r4 * r2, y * r4 * r2))):
        J_intr[:, 0, col], J_intr[:, 1, col] = fx * gx, fy * gy
    J_intr[:, 0, 6], J_intr[:, 1, 6] = fx * 2.0 * x * y, fy * (r2 + 2.0 * y * y)
    J_intr[:, 0, 7], J_intr[:, 1, 7] = fx * (r2 + 2.0 * x * x), fy * 2.0 * x * y
    # d (xd, yd) / d (x, y)
    cross = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    dxx = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    dyy = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    inv_z = 1.0 / Z
    J_X = np.empty((n, 2, 3))
    J_X[:, 0, 0], J_X[:, 0, 1] = fx * dxx * inv_z, fx * cross * inv_z
    J_X[:, 0, 2] = -fx * (dxx * x + cross * y) * inv_z
    J_X[:, 1, 0], J_X[:, 1, 1] = fy * cross * inv_z, fy * dyy * inv_z
    J_X[:, 1, 2] = -fy * (cross * x + dyy * y) * inv_z
    return pix, J_intr, J_X


# --- the layout -----------------------------------------------------------------------

@dataclass
class ParameterLayout:
    """Where each parameter lives in the vector, and the fixed data the model needs."""

    camera_ids: list[str]
    frames: list[FrameObservation]
    gauge: Gauge
    options: ModelOptions
    C_k_b0: dict[str, Array]
    C_t_w0: Array
    # derived
    tt_frames: list[int] = field(init=False)
    free_frames: list[int] = field(init=False)

    def __post_init__(self) -> None:
        if (self.gauge.mount_height_mm is None) == (self.gauge.body_origin_world_z_mm is None):
            raise ValueError("the solver needs exactly one gauge: mount_height_mm or body_origin_world_z_mm")
        self.tt_frames = [i for i, f in enumerate(self.frames) if f.kind == "turntable"]
        self.free_frames = [i for i, f in enumerate(self.frames) if f.kind == "free"]
        k = len(self.camera_ids)
        self.o_turntable = k * CAMERA_BLOCK
        self.o_nonorth = self.o_turntable + 6
        self.o_readings = self.o_nonorth + (1 if self.options.estimate_nonorthogonality else 0)
        self.o_free = self.o_readings + 2 * len(self.tt_frames)
        self.size = self.o_free + 6 * len(self.free_frames)
        # per-corner bookkeeping
        counts = [len(f.image_points) for f in self.frames]
        self.corner_frame = np.repeat(np.arange(len(self.frames)), counts)
        cam_index = {c: n for n, c in enumerate(self.camera_ids)}
        self.frame_camera = np.array([cam_index[f.camera_id] for f in self.frames])
        self.corner_camera = self.frame_camera[self.corner_frame]
        self.object_points = np.concatenate([f.object_points for f in self.frames])
        self.image_points = np.concatenate([f.image_points for f in self.frames])
        self.readings_rad = np.radians(np.array([self.frames[i].reading_deg for i in self.tt_frames]).reshape(-1, 2))
        self.n_corners = len(self.object_points)

    def camera_offset(self, k: int) -> int:
        return k * CAMERA_BLOCK

    # --- names, for reporting and for observability messages
    def names(self) -> list[str]:
        out: list[str] = []
        for c in self.camera_ids:
            out += [f"{c}.{n}" for n in INTRINSIC_NAMES]
            out += [f"{c}.rotation_body_{a}" for a in "xyz"] + [f"{c}.r_bk_b_{a}" for a in "xyz"]
        out += [f"C_t_w.rotation_{a}" for a in "xyz"] + [f"r_wt_w_{a}" for a in "xyz"]
        if self.options.estimate_nonorthogonality:
            out.append("axis_nonorthogonality")
        for i in self.tt_frames:
            out += [f"{self.frames[i].frame_id}.d_main", f"{self.frames[i].frame_id}.d_aux"]
        for i in self.free_frames:
            out += [f"{self.frames[i].frame_id}.pose_{n}" for n in ("rx", "ry", "rz", "tx", "ty", "tz")]
        return out

    # --- the model
    def world_to_camera(self, x: Array) -> tuple[Array, Array]:
        """Per frame, OpenCV's world-to-camera rotation (F, 3, 3) and translation (F, 3) mm."""
        F = len(self.frames)
        R = np.empty((F, 3, 3))
        t = np.empty((F, 3))
        if self.tt_frames:
            R[self.tt_frames], t[self.tt_frames] = self._turntable_poses(x)
        if self.free_frames:
            p = x[self.o_free:self.size].reshape(-1, 6)
            R[self.free_frames] = rodrigues(p[:, :3])
            t[self.free_frames] = p[:, 3:]
        return R, t

    def C_t_w(self, x: Array) -> Array:
        return rodrigues(x[self.o_turntable:self.o_turntable + 3]) @ self.C_t_w0

    def r_wt_w(self, x: Array) -> Array:
        return x[self.o_turntable + 3:self.o_turntable + 6]

    def C_k_b(self, x: Array, k: int) -> Array:
        o = self.camera_offset(k) + len(INTRINSIC_NAMES)
        return rodrigues(x[o:o + 3]) @ self.C_k_b0[self.camera_ids[k]]

    def r_bk_b(self, x: Array, k: int) -> Array:
        o = self.camera_offset(k) + len(INTRINSIC_NAMES) + 3
        return x[o:o + 3]

    def intrinsics(self, x: Array, k: int) -> Array:
        o = self.camera_offset(k)
        return x[o:o + len(INTRINSIC_NAMES)]

    def mount_height(self, x: Array) -> float:
        """h in mm: the gauge itself, or derived from the caliper value: (b_z - r_wt_z) / C_t^w[2, 2]."""
        if self.gauge.mount_height_mm is not None:
            return float(self.gauge.mount_height_mm)
        return float((self.gauge.body_origin_world_z_mm - self.r_wt_w(x)[2]) / self.C_t_w(x)[2, 2])

    def nonorthogonality_rad(self, x: Array) -> float:
        return float(np.radians(x[self.o_nonorth])) if self.options.estimate_nonorthogonality else 0.0

    def reading_corrections_rad(self, x: Array) -> Array:
        return x[self.o_readings:self.o_free].reshape(-1, 2) * ARCSEC

    def C_b_t(self, x: Array) -> Array:
        """Body-to-turntable rotations (T, 3, 3) at the corrected readings of the turntable frames."""
        ang = self.readings_rad + self.reading_corrections_rad(x)
        Rm, Ra = rot_z(ang[:, 0]), rot_x(ang[:, 1])
        N = rot_y(self.nonorthogonality_rad(x))
        if Kinematics(self.options.kinematics) is Kinematics.OUTER_AUX_X:
            return Ra @ N @ Rm
        return Rm @ N @ Ra

    def _turntable_poses(self, x: Array) -> tuple[Array, Array]:
        C_t_w, r_wt_w, h = self.C_t_w(x), self.r_wt_w(x), self.mount_height(x)
        C_b_w = C_t_w @ self.C_b_t(x)                                      # (T, 3, 3)
        cams = self.frame_camera[self.tt_frames]
        C_k_b = np.stack([self.C_k_b(x, k) for k in range(len(self.camera_ids))])[cams]
        r_bk_b = np.stack([self.r_bk_b(x, k) for k in range(len(self.camera_ids))])[cams]
        C_k_w = C_b_w @ C_k_b
        r_wk_w = r_wt_w + np.einsum("tij,tj->ti", C_b_w, r_bk_b + np.array([0.0, 0.0, h]))
        R = np.transpose(C_k_w, (0, 2, 1))
        return R, -np.einsum("tij,tj->ti", R, r_wk_w)

    def project(self, x: Array) -> Array:
        """Pixel positions (N, 2) of all observed corners under parameters ``x``."""
        R, t = self.world_to_camera(x)
        f = self.corner_frame
        X_cam = np.einsum("nij,nj->ni", R[f], self.object_points) + t[f]
        intr = np.stack([self.intrinsics(x, k) for k in range(len(self.camera_ids))])[self.corner_camera]
        return distort_project(X_cam, intr)

    def residuals(self, x: Array, sigma_px: float) -> Array:
        """Weighted residuals: corner misfits in units of σ_px, then the reading priors in units of their σ."""
        pix = ((self.project(x) - self.image_points) / sigma_px).ravel()
        prior = x[self.o_readings:self.o_free] / self.options.reading_sigma_arcsec
        return np.concatenate([pix, prior])

    def jacobian_blocks(self, x: Array, sigma_px: float) -> list[tuple[Array, Array, Array]]:
        """The corner rows of the exact Jacobian of ``residuals(x, sigma_px)``, as dense per-corner blocks.

        Each block is (corner indices (N,), columns (N, W), values (N, 2, W)): a corner's two
        residuals depend only on its camera's intrinsics and on its frame's pose parameters, so
        every corner of one frame has the same W columns (turntable frames: 9 intrinsics, ρ_k,
        r_bk^b, τ, r_wt^w, the frame's two reading corrections, [ε]; free frames: 9 intrinsics
        and the frame's pose). Corners are in frame order within a block.

        Chain rule, no finite differences: d pixel / d camera-frame point (``distort_project_jacobian``)
        times d point / d parameter. Rotations are left perturbations, exp([v + dv]x) =
        exp([J_l(v) dv]x) exp([v]x), so a rotation parameter's column carries SO(3)'s left Jacobian
        J_l. A rotation ω (world frame) of the body about the turntable moves a corner's camera-frame
        point by R [P - r_wt^w]x ω, whatever the camera's place on the body.
        """
        R, t = self.world_to_camera(x)
        f = self.corner_frame
        RP = np.einsum("nij,nj->ni", R[f], self.object_points)
        intr = np.stack([self.intrinsics(x, k) for k in range(len(self.camera_ids))])[self.corner_camera]
        _, J_intr, J_X = distort_project_jacobian(RP + t[f], intr)
        J_intr /= sigma_px
        J_X /= sigma_px
        offsets = np.array([self.camera_offset(k) for k in range(len(self.camera_ids))])
        intr_cols = offsets[self.corner_camera][:, None] + np.arange(len(INTRINSIC_NAMES))
        blocks: list[tuple[Array, Array, Array]] = []
        parts = []
        if self.tt_frames:
            parts.append(self._turntable_block(x, R, J_X))
        if self.free_frames:
            free_pos = np.full(len(self.frames), -1)
            free_pos[self.free_frames] = np.arange(len(self.free_frames))
            c = np.nonzero(free_pos[f] >= 0)[0]
            fp = free_pos[f[c]]
            v = x[self.o_free:self.size].reshape(-1, 6)[:, :3]
            dX = np.empty((len(c), 3, 6))
            dX[:, :, :3] = -skew(RP[c]) @ left_jacobian(v)[fp]
            dX[:, :, 3:] = np.eye(3)
            parts.append((c, self.o_free + 6 * fp[:, None] + np.arange(6), J_X[c] @ dX))
        for c, cols, vals in parts:
            blocks.append((c, np.concatenate([intr_cols[c], cols], axis=1),
                           np.concatenate([J_intr[c], vals], axis=2)))
        return blocks

    def jacobian(self, x: Array, sigma_px: float) -> csr_matrix:
        """The exact Jacobian of ``residuals(x, sigma_px)`` as a sparse matrix (see ``jacobian_blocks``)."""
        from scipy.sparse import csr_matrix
        rows_l, cols_l, vals_l = [], [], []
        for c, cols, vals in self.jacobian_blocks(x, sigma_px):
            W = cols.shape[1]
            rows_l.append(np.broadcast_to((2 * c[:, None] + np.arange(2))[:, :, None], (len(c), 2, W)).ravel())
            cols_l.append(np.broadcast_to(cols[:, None, :], (len(c), 2, W)).ravel())
            vals_l.append(vals.ravel())
        n_pix, n_prior = 2 * self.n_corners, 2 * len(self.tt_frames)
        rows_l.append(n_pix + np.arange(n_prior))
        cols_l.append(self.o_readings + np.arange(n_prior))
        vals_l.append(np.full(n_prior, 1.0 / self.options.reading_sigma_arcsec))
        return csr_matrix((np.concatenate(vals_l), (np.concatenate(rows_l), np.concatenate(cols_l))),
                          shape=(n_pix + n_prior, self.size))

    def normal_equations(self, x: Array, sigma_px: float, row_weights: Array | None = None,
                         r: Array | None = None) -> tuple[Array, Array | None]:
        """J^T W² J (dense, parameters x parameters) and, given residuals ``r``, J^T W² r.

        ``row_weights`` W: one weight per residual (all ones by default), e.g. IRLS weights. Built
        frame by frame from ``jacobian_blocks``: the frames of a block (same columns) are stacked,
        zero-padded to the most corners, into one batched product (F, W, 2n) @ (F, 2n, W), and the
        F small W x W results are added into A by one bincount; so its cost is linear in the frames,
        no residuals x parameters matrix is ever formed and no Python loop runs per frame.
        """
        n_pix, size = 2 * self.n_corners, self.size
        w = np.ones(n_pix + 2 * len(self.tt_frames)) if row_weights is None else row_weights
        A = np.zeros(size * size)
        g = None if r is None else np.zeros(size)
        w_pix = w[:n_pix].reshape(-1, 2)
        wr_pix = None if r is None else (w[:n_pix] * r[:n_pix]).reshape(-1, 2)
        for c, cols, vals in self.jacobian_blocks(x, sigma_px):
            W = cols.shape[1]
            frame = self.corner_frame[c]
            starts = np.r_[0, np.flatnonzero(np.diff(frame)) + 1]
            counts = np.diff(np.r_[starts, len(c)])
            slot = (np.repeat(np.arange(len(starts)), counts), np.arange(len(c)) - np.repeat(starts, counts))
            V = np.zeros((len(starts), int(counts.max()), 2, W))
            V[slot] = vals * w_pix[c][:, :, None]
            V = V.reshape(len(starts), -1, W)                                   # (F, 2n, W), weighted
            idx = cols[starts]                                                  # (F, W) columns per frame
            A += np.bincount((idx[:, :, None] * size + idx[:, None, :]).ravel(),
                             np.matmul(V.transpose(0, 2, 1), V).ravel(), minlength=size * size)
            if g is not None:
                R = np.zeros((len(starts), int(counts.max()), 2))
                R[slot] = wr_pix[c]
                g += np.bincount(idx.ravel(), np.einsum("fkw,fk->fw", V, R.reshape(len(starts), -1)).ravel(),
                                 minlength=size)
        A = A.reshape(size, size)
        prior = np.arange(2 * len(self.tt_frames))
        inv_sr = 1.0 / self.options.reading_sigma_arcsec
        A[self.o_readings + prior, self.o_readings + prior] += (w[n_pix + prior] * inv_sr) ** 2
        if g is not None:
            g[self.o_readings + prior] += inv_sr * (w * w * r)[n_pix + prior]
        return A, g

    def _turntable_block(self, x: Array, R: Array, J_X: Array) -> tuple[Array, Array, Array]:
        """The turntable corners' columns: ρ_k, r_bk^b, τ, r_wt^w, (δmain, δaux), [ε], and their values."""
        K = len(self.camera_ids)
        tt_pos = np.full(len(self.frames), -1)
        tt_pos[self.tt_frames] = np.arange(len(self.tt_frames))
        c = np.nonzero(tt_pos[self.corner_frame] >= 0)[0]
        fr = self.corner_frame[c]
        tp, k = tt_pos[fr], self.corner_camera[c]
        Rc, P = R[fr], self.object_points[c]
        C_t_w, r_wt, h = self.C_t_w(x), self.r_wt_w(x), self.mount_height(x)
        C_bt = self.C_b_t(x)
        C_b_w = C_t_w @ C_bt                                              # (T, 3, 3)
        C_k_b = np.stack([self.C_k_b(x, j) for j in range(K)])
        r_bk = np.stack([self.r_bk_b(x, j) for j in range(K)])
        rho = np.stack([x[self.camera_offset(j) + 9:self.camera_offset(j) + 12] for j in range(K)])
        cams_t = self.frame_camera[self.tt_frames]
        r_wk = r_wt + np.einsum("tij,tj->ti", C_b_w, r_bk[cams_t] + np.array([0.0, 0.0, h]))
        y = np.einsum("nji,nj->ni", C_b_w[tp], P - r_wk[tp])                # C_b^w^T (P - r_wk^w)
        W = 14 + (1 if self.options.estimate_nonorthogonality else 0)
        dX = np.empty((len(c), 3, W))
        C_k_bT = np.transpose(C_k_b, (0, 2, 1))[k]
        dX[:, :, 0:3] = C_k_bT @ skew(y) @ left_jacobian(rho)[k]
        dX[:, :, 3:6] = -C_k_bT
        RS = Rc @ skew(P - r_wt)                                            # d X / d ω (world rotation of the body)
        dX[:, :, 6:9] = RS @ left_jacobian(x[self.o_turntable:self.o_turntable + 3])
        dX[:, :, 9:12] = -Rc
        ang = self.readings_rad + self.reading_corrections_rad(x)
        Rm, Ra, N = rot_z(ang[:, 0]), rot_x(ang[:, 1]), rot_y(self.nonorthogonality_rad(x))
        e_x, e_y, e_z = np.eye(3)
        if Kinematics(self.options.kinematics) is Kinematics.OUTER_AUX_X:    # C_b^t = Ra N Rm
            w_main, w_aux, w_eps = Ra @ (N @ e_z), np.broadcast_to(e_x, (len(ang), 3)), Ra @ e_y
        else:                                                               # C_b^t = Rm N Ra
            w_main, w_aux, w_eps = np.broadcast_to(e_z, (len(ang), 3)), Rm @ (N @ e_x), Rm @ e_y
        to_world = lambda w: np.einsum("ij,tj->ti", C_t_w, w)[tp]  # noqa: E731
        dX[:, :, 12] = np.einsum("nij,nj->ni", RS, to_world(w_main)) * ARCSEC
        dX[:, :, 13] = np.einsum("nij,nj->ni", RS, to_world(w_aux)) * ARCSEC
        if self.options.estimate_nonorthogonality:
            dX[:, :, 14] = np.einsum("nij,nj->ni", RS, to_world(w_eps)) * np.radians(1.0)
        if self.gauge.mount_height_mm is None:
            # h = (b_z - r_wt_z) / C_t^w[2, 2]: it moves with r_wt_z and with τ.
            dX_dh = -np.einsum("nij,nj->ni", Rc, C_b_w[tp][:, :, 2])
            C22 = C_t_w[2, 2]
            dh_dw = -(h / C22) * np.array([C_t_w[1, 2], -C_t_w[0, 2], 0.0])
            dh_dtau = dh_dw @ left_jacobian(x[self.o_turntable:self.o_turntable + 3])
            dX[:, :, 11] += dX_dh * (-1.0 / C22)
            dX[:, :, 6:9] += dX_dh[:, :, None] * dh_dtau[None, None, :]
        ko = np.array([self.camera_offset(j) for j in range(K)])[k]
        cols = np.empty((len(c), W), dtype=int)
        cols[:, 0:6] = ko[:, None] + len(INTRINSIC_NAMES) + np.arange(6)
        cols[:, 6:12] = self.o_turntable + np.arange(6)
        cols[:, 12] = self.o_readings + 2 * tp
        cols[:, 13] = self.o_readings + 2 * tp + 1
        if self.options.estimate_nonorthogonality:
            cols[:, 14] = self.o_nonorth
        return c, cols, J_X[c] @ dX

    def nuisance_blocks(self) -> list[Array]:
        """Index arrays (n, k) of the per-frame parameters: each turntable frame's two reading
        corrections, each free frame's pose. In the normal matrix every such block couples only with
        itself and with the shared parameters (cameras, turntable, ε, all before ``o_readings``), so
        the nuisance part is block diagonal."""
        out = []
        if self.tt_frames:
            out.append(self.o_readings + np.arange(2 * len(self.tt_frames)).reshape(-1, 2))
        if self.free_frames:
            out.append(self.o_free + np.arange(6 * len(self.free_frames)).reshape(-1, 6))
        return out

    def sparsity(self) -> csr_matrix:
        """Which residual depends on which parameter (for scipy's grouped finite differences)."""
        from scipy.sparse import coo_matrix
        n_pix = 2 * self.n_corners
        frame_of_row = np.repeat(self.corner_frame, 2)
        tt_pos = {i: n for n, i in enumerate(self.tt_frames)}
        free_pos = {i: n for n, i in enumerate(self.free_frames)}
        rows: list[Array] = []
        cols: list[Array] = []
        for i, frame in enumerate(self.frames):
            r = np.nonzero(frame_of_row == i)[0]
            ko = self.camera_offset(int(self.frame_camera[i]))
            c = list(range(ko, ko + len(INTRINSIC_NAMES)))
            if frame.kind == "turntable":
                n = tt_pos[i]
                c += list(range(ko + len(INTRINSIC_NAMES), ko + CAMERA_BLOCK))
                c += list(range(self.o_turntable, self.o_turntable + 6))
                c += [self.o_readings + 2 * n, self.o_readings + 2 * n + 1]
                if self.options.estimate_nonorthogonality:
                    c.append(self.o_nonorth)
            else:
                n = free_pos[i]
                c += list(range(self.o_free + 6 * n, self.o_free + 6 * n + 6))
            rows.append(np.repeat(r, len(c)))
            cols.append(np.tile(np.array(c), len(r)))
        prior = np.arange(2 * len(self.tt_frames))
        rows.append(n_pix + prior)
        cols.append(self.o_readings + prior)
        r_all, c_all = np.concatenate(rows), np.concatenate(cols)
        shape = (n_pix + len(prior), self.size)
        return coo_matrix((np.ones(len(r_all), dtype=np.int8), (r_all, c_all)), shape=shape).tocsr()
