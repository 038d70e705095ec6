"""Navigation from LED beacons: the body's pose in the beacon frame from one synchronised capture.

Frames and symbols as ../shared/design/CONVENTIONS.md and the paper's eq. (2). The beacon
frame n ("world" of Section 5: turntable-centred, axes parallel to the turntable's) holds the
surveyed beacons P_i (mm). The pose is C_w^b (beacon frame to body, the paper's C_w^b) and
O_b's position r_wb^w (mm, in the beacon frame). A beacon lands in camera k at

    p_k = C_b^k (C_w^b (P_i - r_wb^w) - r_bk^b),     (u, v) = OpenCV projection of p_k

with the calibrated C_k^b, r_bk^b and intrinsics (distortion k1, k2, p1, p2, k3). The body is
a generalised camera: every camera's beacons enter one least-squares problem, so three
beacons in total are enough however they are split across cameras.

Estimation: generalised least squares over all observations at once. The residual
covariance is σ_c² I (centroid noise, px) + G Σ_P Gᵀ (the beacons' survey error, mm,
through the projection's Jacobian G) [+ H Σ_cal Hᵀ, the calibration's 1σ from the result
when asked], recomputed each Gauss-Newton step; the pose's covariance is (Jᵀ Σ⁻¹ J)⁻¹.
Attitude increments are small rotations δ about the body axes, C_w^b ← exp([δ]x) C_w^b,
so ``sigma.rotation_deg`` is the 1σ of frames.rotation_error_body_deg(C_est, C_true).

Correspondence without a human, never confidently wrong:

* hypotheses from minimal sets: for every triple of blobs (spread over cameras first) and
  every ordered triple of beacons, a generalised P3P (each ray from its own camera's centre;
  the three distances along the rays by Newton's method from a grid of starts, batched over
  all hypotheses; then absolute orientation) gives candidate poses, scored by how many blobs
  they explain (reprojection within a gate) and how many beacons they predict in view that
  no blob shows; the best few with distinct assignments are refined (matching, GLS fit,
  outliers beyond OUTLIER_SIGMA of the centroid and survey σ rejected: RANSAC-style
  consensus, then a residual test);
* a prior pose (previous pose, turntable reading) has an uncertainty (``prior_sigma_deg``
  about each body axis, ``prior_sigma_mm`` per axis; defaults 5° and 50 mm, a turntable
  whose zero is not the beacon frame's): the search keeps only candidates within twice the
  gate, matching at the prior itself adds one more, and every refined hypothesis is scored
  by χ² of its fit + MISSING_CHI2 per unseen beacon + its squared Mahalanobis distance to
  the prior. A pose farther than PRIOR_GATE_SIGMA from the prior is never returned
  (``reason="prior_mismatch"``, also when a pose outside the gate explains the blobs better);
* the best is returned only when no distinct pose (more than AMBIGUITY_SIGMA apart) that
  explains as many blobs scores within AMBIGUITY_CHI2 of it; else the capture is refused,
  naming both (``reason="ambiguous"``). Without a prior, three beacons are then ambiguous
  (any three fit exactly) unless ``max_tilt_deg`` leaves one candidate.

Measured on the paper-navigation renders (one beacon draw, 20 headings with >= 3 blobs): a
prior 3° or 8° off (σ 5°, 50 mm) gives the right pose on all 20; 30° off is refused on 17
and on 3 gives a wrong pose that lies within the gate (3.0-3.9σ of the prior: the prior,
6σ off, is what is wrong there). Without a prior, ``max_tilt_deg=3`` resolves all 20.

Robustness: beacons predicted in view but not seen are reported as missing; an unexplained
blob near an unmatched beacon is reported as that beacon off its surveyed position.
Fewer than three identified beacons is a refusal (``NavigationRefused(reason="too_few")``)
unless a prior is given and ``fallback_to_prior`` is set: then the prior comes back,
marked ``source="prior"`` (its 1σ and RMS null in JSON).
"""

from __future__ import annotations

import csv
import io
import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.camera import PinholeCamera
from solver.dataset import ResultDocument
from solver.frames import (
    Mat3, Vec3, euler213_sigma_deg, euler213_to_matrix, matrix_to_euler213, matrix_to_rotvec, rotvec_to_matrix,
)

Array = NDArray[np.float64]

OUTLIER_SIGMA = 4.0
"""An observation whose Mahalanobis residual sqrt(rᵀ Σ⁻¹ r) over its two coordinates exceeds this is rejected."""
MATCH_GATE_PX = 40.0
"""Gate (px) between a blob and a beacon's predicted pixel when matching from a prior or a hypothesis."""
REFINE_GATE_SIGMA = 6.0
"""After a fit, a blob is re-matched if within this many σ of its prediction (σ from the pose and beacon covariance)."""
MIN_GATE_PX = 6.0
OFF_POSITION_PX = 150.0
"""An unexplained blob this near a beacon predicted in view but unmatched is reported as that beacon, rejected."""
IN_VIEW_MARGIN_PX = 15.0
"""A beacon predicted this far inside the image and not seen counts as missing."""
CALIBRATION_BLOCK = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "rot_x", "rot_y", "rot_z", "x", "y", "z")
"""Per-camera calibration parameters for propagation: intrinsics (px, -), C_k^b = exp([ρ]x) C_k^b,0 (rad), r_bk^b (mm)."""


class NavigationError(ValueError):
    """Bad input to navigation (files, beacons, rig)."""


class NavigationRefused(NavigationError):
    """No pose can be given: ``reason`` is ``too_few``, ``ambiguous`` or ``prior_mismatch``; ``seen``: blobs per camera.

    ``details["poses"]``: the poses concerned (Euler 2-1-3 deg, mm, beacons per camera, σ from the prior).
    """

    def __init__(self, message: str, reason: str, seen: dict[str, int] | None = None,
                 details: dict | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.seen = seen or {}
        self.details = details or {}


# --- the rig and the beacon map ------------------------------------------------------------

@dataclass(frozen=True)
class RigCamera:
    """One calibrated camera of the body: intrinsics, C_k^b, r_bk^b (mm) and the calibration's 1σ.

    ``sigma`` (15,) in CALIBRATION_BLOCK order: px, unitless, rad, mm; zeros when unknown.
    """

    id: str
    camera: PinholeCamera
    C_k_b: Mat3
    r_bk_b: Vec3
    sigma: Array = field(default_factory=lambda: np.zeros(15))

    @property
    def C_b_k(self) -> Mat3:
        return self.C_k_b.T


@dataclass(frozen=True)
class Rig:
    cameras: dict[str, RigCamera]

    @classmethod
    def from_result(cls, result: ResultDocument, sizes: Mapping[str, tuple[int, int]] | None = None,
                    default_size: tuple[int, int] = (1280, 1024)) -> "Rig":
        """The rig of a result document; ``sizes`` camera id -> (width, height) px (result.json has none).

        The calibration's 1σ comes from each camera's ``sigma`` (fx, fy, cx, cy, dist,
        rotation_body_deg, position_in_body_mm); result.json holds no correlations, so any
        propagation of it treats the parameters as independent.
        """
        cams = {}
        for cid, c in result.cameras.items():
            w, h = (sizes or {}).get(cid, default_size)
            s = c.sigma
            sig = np.zeros(15) if s is None else np.nan_to_num(s.vector(), nan=0.0)  # null σ: unknown, as 0 here
            cams[cid] = RigCamera(cid, PinholeCamera.from_intrinsics(c.intrinsics, w, h),
                                  np.asarray(c.rotation_cam_to_body, float), np.asarray(c.position_in_body_mm, float),
                                  sig)
        return cls(cams)

    @property
    def ids(self) -> list[str]:
        return list(self.cameras)


@dataclass(frozen=True)
class BeaconMap:
    """Surveyed beacons: ids, positions (N, 3) mm in the beacon frame, survey 1σ (N,) mm per axis."""

    ids: tuple[str, ...]
    positions_mm: Array
    sigma_mm: Array

    def __post_init__(self) -> None:
        if len(self.ids) != len(set(self.ids)):
            raise NavigationError(f"beacon ids must be unique, got {list(self.ids)}")
        if self.positions_mm.shape != (len(self.ids), 3) or self.sigma_mm.shape != (len(self.ids),):
            raise NavigationError("beacon positions must be (N, 3) and sigmas (N,)")

    @classmethod
    def from_arrays(cls, positions_mm: ArrayLike, sigma_mm: float | ArrayLike = 0.0,
                    ids: Iterable[object] | None = None) -> "BeaconMap":
        P = np.asarray(positions_mm, dtype=float).reshape(-1, 3)
        names = tuple(str(i) for i in (ids if ids is not None else range(len(P))))
        return cls(names, P, np.broadcast_to(np.asarray(sigma_mm, dtype=float), (len(P),)).copy())

    def __len__(self) -> int:
        return len(self.ids)

    def index(self, beacon_id: object) -> int:
        return self.ids.index(str(beacon_id))


BEACON_COLUMNS = ("id", "x_mm", "y_mm", "z_mm")
"""Required columns of a beacons CSV; ``sigma_mm`` (survey 1σ per axis, mm) is optional."""


def parse_beacons_csv(text: str, source: str = "beacons.csv", default_sigma_mm: float = 0.0) -> BeaconMap:
    """A beacon map from CSV text with the header ``id,x_mm,y_mm,z_mm`` and optional ``sigma_mm``.

    Validated where it enters: a header with missing, unknown or repeated columns, a row with
    more or fewer fields than the header, an empty or repeated id, a non-numeric or non-finite
    value, a negative sigma_mm: NavigationError, one line naming ``source`` and the row
    (row 1 is the header).
    """
    if "\x00" in text:
        raise NavigationError(f"{source}: not a text CSV (NUL bytes)")
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:
        raise NavigationError(f"{source}: not a valid CSV: {exc}") from None
    numbered = [(n, [c.strip() for c in r]) for n, r in enumerate(rows, start=1) if any(c.strip() for c in r)]
    if not numbered:
        raise NavigationError(f"{source}: empty; want a header id,x_mm,y_mm,z_mm[,sigma_mm] and a row per beacon")
    hrow, header = numbered[0]
    allowed = set(BEACON_COLUMNS) | {"sigma_mm"}
    missing = [c for c in BEACON_COLUMNS if c not in header]
    unknown = [c for c in header if c not in allowed]
    repeated = sorted({c for c in header if header.count(c) > 1})
    if missing or unknown or repeated:
        what = "; ".join(x for x in (f"missing {missing}" if missing else "", f"unknown {unknown}" if unknown else "",
                                     f"repeated {repeated}" if repeated else "") if x)
        raise NavigationError(f"{source}: row {hrow}: header must be id,x_mm,y_mm,z_mm[,sigma_mm] ({what})")
    col = {c: header.index(c) for c in header}
    ids: list[str] = []
    pos, sig = [], []
    for n, row in numbered[1:]:
        if len(row) != len(header):
            raise NavigationError(f"{source}: row {n}: {len(row)} fields, the header has {len(header)}")
        bid = row[col["id"]]
        if not bid:
            raise NavigationError(f"{source}: row {n}: empty id")
        if bid in ids:
            raise NavigationError(f"{source}: row {n}: beacon id {bid!r} repeated (first in an earlier row)")
        values = []
        for c in ("x_mm", "y_mm", "z_mm", "sigma_mm"):
            if c not in col:
                continue
            cell = row[col[c]]
            if c == "sigma_mm" and cell == "":
                values.append(default_sigma_mm)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise NavigationError(f"{source}: row {n}: {c} is not a number: {cell[:40]!r}") from None
            if not np.isfinite(v):
                raise NavigationError(f"{source}: row {n}: {c} must be finite, got {cell[:40]!r}")
            values.append(v)
        if "sigma_mm" not in col:
            values.append(default_sigma_mm)
        if values[3] < 0:
            raise NavigationError(f"{source}: row {n}: sigma_mm must be >= 0, got {values[3]:g}")
        ids.append(bid)
        pos.append(values[:3])
        sig.append(values[3])
    if not ids:
        raise NavigationError(f"{source}: no beacons (only a header)")
    return BeaconMap(tuple(ids), np.array(pos, float), np.array(sig, float))


def load_beacons_csv(path: str | os.PathLike[str], default_sigma_mm: float = 0.0) -> BeaconMap:
    """``parse_beacons_csv`` of a file: an unreadable or undecodable (binary) file is a one-line NavigationError."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise NavigationError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise NavigationError(f"{p}: row {line}: not UTF-8 text (byte {data[exc.start]:#04x} at offset "
                              f"{exc.start}); want a CSV id,x_mm,y_mm,z_mm[,sigma_mm]") from None
    return parse_beacons_csv(text, str(p), default_sigma_mm)


def beacons_csv(beacons: BeaconMap) -> str:
    """The CSV text of a beacon map (header id,x_mm,y_mm,z_mm,sigma_mm)."""
    lines = ["id,x_mm,y_mm,z_mm,sigma_mm"]
    for i, p, s in zip(beacons.ids, beacons.positions_mm, beacons.sigma_mm):
        lines.append(f"{i},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},{s:.4f}")
    return "\n".join(lines) + "\n"


# --- projection with Jacobians ------------------------------------------------------------

@dataclass(frozen=True)
class Pose:
    """C_w^b (beacon frame to body) and r_wb^w, O_b in the beacon frame (mm)."""

    C_w_b: Mat3
    r_wb_w: Vec3

    @classmethod
    def from_euler(cls, euler_213_deg: ArrayLike, position_mm: ArrayLike) -> "Pose":
        """From the Euler 2-1-3 angles (deg) of C_w^b and O_b's position (mm)."""
        return cls(euler213_to_matrix(euler_213_deg), np.asarray(position_mm, dtype=float))

    def perturbed(self, dx: ArrayLike) -> "Pose":
        """exp([δ]x) C_w^b and r + dr for dx = (δ rad, dr mm)."""
        dx = np.asarray(dx, dtype=float)
        return Pose(_batch_rotvec(dx[None, :3])[0] @ self.C_w_b, self.r_wb_w + dx[3:])

    def euler_213_deg(self, nominal_deg: ArrayLike | None = None) -> Vec3:
        return matrix_to_euler213(self.C_w_b, nominal_deg)


def _distortion(x: Array, y: Array, k1, k2, p1, p2, k3) -> tuple[Array, Array, Array, Array, Array]:  # noqa: ANN001
    """OpenCV's distortion of normalised points: (x_d, y_d) and the Jacobian d(x_d, y_d)/d(x, y)
    as [[a, b], [b, c]] (it is symmetric). Coefficients may be scalars or per-point arrays."""
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    a = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    c = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, a, b, c


def distort(cam: PinholeCamera, x: Array, y: Array) -> tuple[Array, Array, Array]:
    """Pixels (u, v) of normalised points (x, y) and d(u, v)/d(x, y) (..., 2, 2): OpenCV's model."""
    K, d = cam.K, cam.dist
    xd, yd, a, b, c = _distortion(x, y, d[0], d[1], d[2], d[3], d[4])
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    u = fx * xd + s * yd + K[0, 2]
    v = fy * yd + K[1, 2]
    D = np.empty(x.shape + (2, 2))
    D[..., 0, 0] = fx * a + s * b
    D[..., 0, 1] = fx * b + s * c
    D[..., 1, 0] = fy * b
    D[..., 1, 1] = fy * c
    return u, v, D


@dataclass
class Projection:
    """Pixels (M, 2) of matched observations, Jacobians w.r.t. the pose (M, 2, 6: δ rad, r mm) and the beacon (M, 2, 3)."""

    uv: Array
    J_pose: Array
    J_beacon: Array
    depth: Array


def _stack(rig_cams: list[RigCamera]) -> tuple[Array, Array, Array]:
    """Per camera C_b^k (K, 3, 3), r_bk^b (K, 3) and (fx, skew, cx, fy, cy, k1, k2, p1, p2, k3) (K, 10)."""
    key = tuple(id(rc) for rc in rig_cams)
    hit = _STACKS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], rig_cams)):
        return hit[1]
    Cbk = np.stack([rc.C_k_b.T for rc in rig_cams])
    rbk = np.stack([rc.r_bk_b for rc in rig_cams])
    prm = np.stack([np.r_[rc.camera.K[0, 0], rc.camera.K[0, 1], rc.camera.K[0, 2], rc.camera.K[1, 1],
                          rc.camera.K[1, 2], rc.camera.dist] for rc in rig_cams])
    if len(_STACKS) > 64:
        _STACKS.clear()
    _STACKS[key] = (list(rig_cams), (Cbk, rbk, prm))
    return Cbk, rbk, prm


_STACKS: dict[tuple, tuple[list, tuple[Array, Array, Array]]] = {}


def project_observations(rig_cams: list[RigCamera], cam_index: NDArray[np.intp], P: Array, pose: Pose) -> Projection:
    """Project beacons P (M, 3) mm, each into camera rig_cams[cam_index[m]], at ``pose`` (all at once)."""
    Cs, rs, ps = _stack(rig_cams)
    Cbk, rbk, prm = Cs[cam_index], rs[cam_index], ps[cam_index]
    q_b = (P - pose.r_wb_w) @ pose.C_w_b.T                     # C_w^b (P - r)
    p = np.einsum("mij,mj->mi", Cbk, q_b - rbk)                 # camera frame
    X, Y, Z = p[:, 0], p[:, 1], p[:, 2]
    Zs = np.where(np.abs(Z) < 1e-9, 1e-9, Z)
    x, y = X / Zs, Y / Zs
    fx, s, cx, fy, cy, k1, k2, p1, p2, k3 = prm.T
    xd, yd, a, b, c = _distortion(x, y, k1, k2, p1, p2, k3)
    uv = np.column_stack([fx * xd + s * yd + cx, fy * yd + cy])
    # d uv / d p_k = D dn, D = d uv / d (x, y), dn = d (x, y) / d p_k
    iz = 1.0 / Zs
    d00, d01, d10, d11 = fx * a + s * b, fx * b + s * c, fy * b, fy * c
    Dp = np.empty((len(P), 2, 3))
    Dp[:, 0, 0], Dp[:, 0, 1] = d00 * iz, d01 * iz
    Dp[:, 0, 2] = -(d00 * x + d01 * y) * iz
    Dp[:, 1, 0], Dp[:, 1, 1] = d10 * iz, d11 * iz
    Dp[:, 1, 2] = -(d10 * x + d11 * y) * iz
    # d p_k / dδ = -C_b^k [q_b]x ; d p_k / dr = -C_b^k C_w^b ; d p_k / dP = C_b^k C_w^b
    G = Dp @ Cbk                                                  # d uv / d q_b   (M, 2, 3)
    J_beacon = G @ pose.C_w_b
    J_pose = np.empty((len(P), 2, 6))
    # -g [q]x for each row g of G: (g [q]x)_j = g · (q x e_j) = (g x q)_j, so -g [q]x = q x g
    J_pose[:, :, :3] = np.cross(q_b[:, None, :], G)
    J_pose[:, :, 3:] = -J_beacon
    return Projection(uv, J_pose, J_beacon, Z)


def project_all(rig: Rig, beacons: BeaconMap, pose: Pose) -> dict[str, tuple[Array, NDArray[np.bool_]]]:
    """Every beacon's pixel in every camera at ``pose``: camera id -> ((N, 2) px, in-front mask (N,))."""
    cams = list(rig.cameras.values())
    N = len(beacons)
    out = {}
    for k, rc in enumerate(cams):
        pr = project_observations(cams, np.full(N, k), beacons.positions_mm, pose)
        out[rc.id] = (pr.uv, pr.depth > 1.0)
    return out


def calibration_jacobian(rc: RigCamera, P: Array, pose: Pose, h: Array | None = None) -> Array:
    """d uv / d calibration (M, 2, 15) of beacons P (M, 3) in camera ``rc``, by central differences."""
    base = np.r_[rc.camera.K[0, 0], rc.camera.K[1, 1], rc.camera.K[0, 2], rc.camera.K[1, 2], rc.camera.dist]
    steps = h if h is not None else np.r_[1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-7, 1e-7, 1e-7,
                                          1e-4, 1e-4, 1e-4]
    out = np.empty((len(P), 2, 15))
    idx = np.zeros(len(P), dtype=np.intp)
    for j in range(15):
        uvs = []
        for sgn in (1.0, -1.0):
            x = np.zeros(15)
            x[j] = sgn * steps[j]
            out_cam = _perturbed_camera(rc, base, x)
            uvs.append(project_observations([out_cam], idx, P, pose).uv)
        out[:, :, j] = (uvs[0] - uvs[1]) / (2.0 * steps[j])
    return out


def _perturbed_camera(rc: RigCamera, base: Array, x: Array) -> RigCamera:
    fx, fy, cx, cy = base[:4] + x[:4]
    K = np.array([[fx, rc.camera.K[0, 1], cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    cam = PinholeCamera(K, base[4:9] + x[4:9], rc.camera.width, rc.camera.height)
    return RigCamera(rc.id, cam, rotvec_to_matrix(x[9:12]) @ rc.C_k_b, rc.r_bk_b + x[12:15], rc.sigma)


# --- generalised least squares --------------------------------------------------------------

@dataclass
class Observations:
    """Matched blobs: camera index (into the rig's camera list), pixel (M, 2), beacon index (M,)."""

    cam_index: NDArray[np.intp]
    uv: Array
    beacon_index: NDArray[np.intp]

    def __len__(self) -> int:
        return len(self.cam_index)

    def subset(self, keep: NDArray[np.bool_]) -> "Observations":
        return Observations(self.cam_index[keep], self.uv[keep], self.beacon_index[keep])


def observation_covariance(proj: Projection, obs: Observations, beacons: BeaconMap, centroid_sigma_px: float,
                           calibration: list[Array] | None = None) -> Array:
    """Covariance (2M, 2M) px² of the residuals: centroid noise + beacon survey error [+ calibration].

    A beacon seen by two cameras correlates the two observations; a camera's calibration error
    correlates all its observations: both are kept. ``calibration``: per observation the
    (2, 15) Jacobian times the camera's 1σ (px per 1σ), or None.
    """
    M = len(obs)
    S = np.eye(2 * M) * centroid_sigma_px**2
    G = proj.J_beacon * beacons.sigma_mm[obs.beacon_index][:, None, None]     # (M, 2, 3) px per 1σ
    Gf = G.reshape(2 * M, 3)
    same = obs.beacon_index[:, None] == obs.beacon_index[None, :]
    S += (Gf @ Gf.T) * np.repeat(np.repeat(same, 2, 0), 2, 1)
    if calibration is not None:
        H = np.stack(calibration).reshape(2 * M, 15)
        same_cam = obs.cam_index[:, None] == obs.cam_index[None, :]
        S += (H @ H.T) * np.repeat(np.repeat(same_cam, 2, 0), 2, 1)
    return S


@dataclass
class Fit:
    pose: Pose
    covariance: Array
    """(6, 6): δ (rad, body axes) then O_b (mm)."""
    residuals_px: Array
    mahalanobis: Array
    """Per observation sqrt(rᵀ Σ_ii⁻¹ r) with its own 2x2 block."""
    iterations: int
    obs_cov: Array


def gls_fit(rig_cams: list[RigCamera], obs: Observations, beacons: BeaconMap, start: Pose,
            centroid_sigma_px: float = 0.05, include_calibration: bool = False, max_iter: int = 12,
            tol: float = 1e-9, calibration_covariance: Array | None = None) -> Fit:
    """Pose by Gauss-Newton on the generalised least squares over all observations (>= 3).

    The residual covariance S is recomputed at each of the first three steps and then kept
    (it moves with the pose only through the projection's Jacobians); the covariance is
    (Jᵀ S⁻¹ J)⁻¹ at the last step, within 1e-9 rad and 1e-6 mm of the returned pose.
    ``calibration_covariance``: a full covariance of the calibration parameters (layout as
    ``calibration_covariance_blocks``); when given (and ``include_calibration``) it replaces
    the cameras' diagonal 1σ, cross terms between cameras included.
    """

    def covariance_at(proj: Projection, pose: Pose) -> Array:
        if not include_calibration:
            return observation_covariance(proj, obs, beacons, centroid_sigma_px, None)
        if calibration_covariance is not None:
            S = observation_covariance(proj, obs, beacons, centroid_sigma_px, None)
            return S + calibration_full_term(rig_cams, obs, P, pose, calibration_covariance)
        return observation_covariance(proj, obs, beacons, centroid_sigma_px,
                                      _calibration_terms(rig_cams, obs, P, pose))

    P = beacons.positions_mm[obs.beacon_index]
    pose = start
    M = len(obs)
    it = 0
    L = S = J = None
    for it in range(1, max_iter + 1):
        proj = project_observations(rig_cams, obs.cam_index, P, pose)
        if it <= 3:
            S = covariance_at(proj, pose)
            L = np.linalg.cholesky(S)
        r = (obs.uv - proj.uv).reshape(2 * M)
        J = proj.J_pose.reshape(2 * M, 6)
        Jw = np.linalg.solve(L, J)
        rw = np.linalg.solve(L, r)
        dx, *_ = np.linalg.lstsq(Jw, rw, rcond=None)
        pose = pose.perturbed(dx)
        if np.abs(dx[:3]).max() < tol and np.abs(dx[3:]).max() < tol * 1e3:  # 1e-9 rad, 1e-6 mm
            break
    if it > 3:   # S was kept from step 3: refresh it at the last pose for the covariance
        S = covariance_at(proj, pose)
        L = np.linalg.cholesky(S)
    Jw = np.linalg.solve(L, J)
    info = Jw.T @ Jw
    cov = np.linalg.pinv(info) if np.linalg.cond(info) > 1e14 else np.linalg.inv(info)
    res = obs.uv - project_observations(rig_cams, obs.cam_index, P, pose).uv
    idx = np.arange(M)
    blocks = S.reshape(M, 2, M, 2)[idx, :, idx, :]                      # (M, 2, 2)
    # Mahalanobis of each observation against its residual's covariance S - J cov Jᵀ (what the
    # fit absorbs matters with few observations); its own block of S where that is singular.
    R = S - J @ cov @ J.T
    Rb = R.reshape(M, 2, M, 2)[idx, :, idx, :]
    det_r = Rb[:, 0, 0] * Rb[:, 1, 1] - Rb[:, 0, 1] * Rb[:, 1, 0]
    det_b = blocks[:, 0, 0] * blocks[:, 1, 1] - blocks[:, 0, 1] * blocks[:, 1, 0]
    use = np.where((det_r > 1e-12 * det_b)[:, None, None], Rb, blocks)
    det = use[:, 0, 0] * use[:, 1, 1] - use[:, 0, 1] * use[:, 1, 0]
    q = (use[:, 1, 1] * res[:, 0] ** 2 - (use[:, 0, 1] + use[:, 1, 0]) * res[:, 0] * res[:, 1]
         + use[:, 0, 0] * res[:, 1] ** 2) / det
    maha = np.sqrt(np.clip(q, 0.0, None))
    return Fit(pose, cov, res, maha, it, S)


def _calibration_terms(rig_cams: list[RigCamera], obs: Observations, P: Array, pose: Pose) -> list[Array] | None:
    if not any(np.any(rc.sigma > 0) for rc in rig_cams):
        return None
    terms: list[Array] = [np.zeros((2, 15))] * len(obs)
    for k in np.unique(obs.cam_index):
        sel = np.nonzero(obs.cam_index == k)[0]
        H = calibration_jacobian(rig_cams[k], P[sel], pose) * rig_cams[k].sigma
        for j, m in enumerate(sel):
            terms[m] = H[j]
    return terms


EXTRINSIC_PARAMETERS = ("rot_x", "rot_y", "rot_z", "x", "y", "z")
"""Per-camera parameters of an extrinsics-only calibration covariance: C_k^b = exp([ρ]x) C_k^b,0 (rad) and r_bk^b (mm)."""


def calibration_covariance_blocks(n_cameras: int, size: int) -> tuple[str, ...]:
    """The per-camera parameter names of a full calibration covariance of ``size`` x ``size``.

    Layout: camera after camera in the rig's order (Rig.ids), each camera's block either
    EXTRINSIC_PARAMETERS (size 6 K: rotation of C_k^b about the body axes, rad, then r_bk^b,
    mm) or CALIBRATION_BLOCK (size 15 K: fx, fy, cx, cy px, k1, k2, p1, p2, k3, then those
    six). Off-diagonal blocks are the cross terms between cameras.
    """
    if size == 6 * n_cameras:
        return EXTRINSIC_PARAMETERS
    if size == 15 * n_cameras:
        return CALIBRATION_BLOCK
    raise NavigationError(f"a calibration covariance for {n_cameras} cameras must be {6 * n_cameras} or "
                          f"{15 * n_cameras} square (per camera: rotation rad + position mm, or all 15), got {size}")


def diagonal_calibration_covariance(rig: Rig, extrinsics_only: bool = False) -> Array:
    """The cameras' own 1σ (RigCamera.sigma) as a full calibration covariance without cross terms.

    (15 K, 15 K) in CALIBRATION_BLOCK order per camera, or (6 K, 6 K) of EXTRINSIC_PARAMETERS
    (rad², mm²) with ``extrinsics_only``; cameras in Rig.ids order.
    """
    cols = [CALIBRATION_BLOCK.index(n) for n in (EXTRINSIC_PARAMETERS if extrinsics_only else CALIBRATION_BLOCK)]
    return np.diag(np.concatenate([rig.cameras[c].sigma[cols] ** 2 for c in rig.ids]))


def _check_calibration_covariance(rig: Rig, cov: ArrayLike | None) -> Array | None:
    if cov is None:
        return None
    S = np.asarray(cov, dtype=float)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise NavigationError(f"calibration covariance must be square, got shape {S.shape}")
    calibration_covariance_blocks(len(rig.ids), S.shape[0])
    if not np.all(np.isfinite(S)) or not np.allclose(S, S.T, rtol=1e-9, atol=1e-18):
        raise NavigationError("calibration covariance must be finite and symmetric")
    w = np.linalg.eigvalsh(S)
    if w.min() < -1e-9 * max(w.max(), 1e-30):
        raise NavigationError(f"calibration covariance is not positive semi-definite (eigenvalue {w.min():.3g})")
    return S


def calibration_full_term(rig_cams: list[RigCamera], obs: Observations, P: Array, pose: Pose, cov: Array) -> Array:
    """(2M, 2M) px² residual covariance from a full calibration covariance ``cov`` (cameras in ``rig_cams`` order)."""
    names = calibration_covariance_blocks(len(rig_cams), cov.shape[0])
    cols = np.array([CALIBRATION_BLOCK.index(n) for n in names])
    n = len(cols)
    M = len(obs)
    H = np.zeros((2 * M, n * len(rig_cams)))
    for k in np.unique(obs.cam_index):
        sel = np.nonzero(obs.cam_index == k)[0]
        Jk = calibration_jacobian(rig_cams[k], P[sel], pose)[:, :, cols]              # (m, 2, n)
        for j, m in enumerate(sel):
            H[2 * m:2 * m + 2, k * n:(k + 1) * n] = Jk[j]
    return H @ cov @ H.T


def calibration_terms(rig_cams: list[RigCamera], obs: Observations, P: Array, pose: Pose) -> list[Array] | None:
    """Per observation d uv / d calibration times the camera's 1σ (2, 15), px per 1σ; None when no camera has a σ."""
    return _calibration_terms(rig_cams, obs, P, pose)


# --- results ----------------------------------------------------------------------------------

@dataclass
class NavigationResult:
    """The body's pose in the beacon frame and what it rests on.

    ``euler_213_deg``: Euler 2-1-3 of C_w^b (a turn Ω of the main axis from the zero pose
    reads ψ = Ω); ``position_mm``: O_b in the beacon frame. ``sigma_*``: 1σ from the
    covariance (beacon survey error included; the calibration's when ``include_calibration``).
    ``source``: ``beacons`` or ``prior`` (fewer than three beacons and a prior was supplied).
    """

    pose: Pose
    euler_213_deg: Vec3
    position_mm: Vec3
    covariance: Array
    sigma_euler_213_deg: Vec3
    sigma_rotation_deg: Vec3
    sigma_position_mm: Vec3
    beacons: dict[str, list[str]]
    """Camera id -> ids of the beacons used, in blob order."""
    rms_px: float
    source: str = "beacons"
    matching: str = "prior"
    """``prior`` (matched from a prior pose) or ``search`` (minimal-set hypotheses)."""
    rejected: list[dict] = field(default_factory=list)
    """Observations left out: {camera, beacon, uv, mahalanobis, reason}."""
    missing: list[dict] = field(default_factory=list)
    """Beacons predicted in view and not seen: {camera, beacon, uv}."""
    unidentified: list[dict] = field(default_factory=list)
    """Blobs no beacon explains: {camera, uv}."""
    hypotheses: int = 0
    residuals_px: dict[str, list[list[float]]] = field(default_factory=dict)

    @property
    def n_beacons(self) -> int:
        return sum(len(v) for v in self.beacons.values())

    def to_json(self) -> dict:
        """The ``mfns navigate --json`` document (issue 7's keys, ``source``, plus diagnostics).

        Strict JSON: a quantity that is not known (the 1σ and RMS of a pose from the prior) is
        null, never NaN or Infinity.
        """
        return finite_json({
            "euler_213_deg": [float(x) for x in self.euler_213_deg],
            "position_mm": [float(x) for x in self.position_mm],
            "sigma": {"euler_213_deg": [float(x) for x in self.sigma_euler_213_deg],
                      "rotation_deg": [float(x) for x in self.sigma_rotation_deg],
                      "position_mm": [float(x) for x in self.sigma_position_mm]},
            "beacons": {k: list(v) for k, v in self.beacons.items()},
            "rms_px": float(self.rms_px),
            "source": self.source,
            "matching": self.matching,
            "rejected": self.rejected,
            "missing": self.missing,
            "unidentified": self.unidentified,
        })


def finite_json(value: object) -> object:
    """``value`` with every non-finite float (NaN, ±Infinity) replaced by None, recursively."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# --- matching -----------------------------------------------------------------------------------

def _flatten(detections: Mapping[str, ArrayLike], rig: Rig) -> tuple[NDArray[np.intp], Array, list[int]]:
    ids = rig.ids
    cam_index, uv, local = [], [], []
    for cid, pts in detections.items():
        if cid not in rig.cameras:
            raise NavigationError(f"camera {cid!r} is not in the calibration result (cameras {ids})")
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        cam_index += [ids.index(cid)] * len(pts)
        uv.append(pts)
        local += list(range(len(pts)))
    uv_all = np.concatenate(uv) if uv else np.zeros((0, 2))
    return np.asarray(cam_index, dtype=np.intp), uv_all, local


def _predict(rig: Rig, beacons: BeaconMap, pose: Pose) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_], Projection]:
    """(K, N, 2) predicted pixels, (K, N) in front, (K, N) in view with the margin, and the flat projection."""
    cams = list(rig.cameras.values())
    K, N = len(cams), len(beacons)
    ci = np.repeat(np.arange(K), N)
    pr = project_observations(cams, ci, np.tile(beacons.positions_mm, (K, 1)), pose)
    uv = pr.uv.reshape(K, N, 2)
    front = (pr.depth > 1.0).reshape(K, N)
    view = np.empty((K, N), bool)
    for k, rc in enumerate(cams):
        view[k] = front[k] & rc.camera.inside(uv[k], IN_VIEW_MARGIN_PX)
    return uv, front, view, pr


def _assign(cam_index: NDArray[np.intp], uv: Array, pred: Array, front: NDArray[np.bool_],
            gate: Array | float) -> NDArray[np.intp]:
    """Greedy one-to-one assignment of blobs to beacons (same camera) by increasing distance within ``gate``.

    ``gate`` scalar px or (K, N) per predicted beacon. Returns the beacon index per blob, -1 for none.
    """
    M = len(cam_index)
    N = pred.shape[1]
    out = np.full(M, -1, dtype=np.intp)
    if M == 0:
        return out
    d = np.linalg.norm(uv[:, None, :] - pred[cam_index], axis=2)          # (M, N)
    g = np.broadcast_to(np.asarray(gate, float), front.shape)[cam_index]
    d = np.where(front[cam_index] & (d <= g), d, np.inf)
    used = np.zeros((pred.shape[0], N), bool)
    order = np.argsort(d, axis=None)
    for flat in order:
        m, n = divmod(int(flat), N)
        if not np.isfinite(d[m, n]):
            break
        if out[m] >= 0 or used[cam_index[m], n]:
            continue
        out[m] = n
        used[cam_index[m], n] = True
    return out


@dataclass
class _Candidate:
    fit: Fit
    obs: Observations
    blob_ids: NDArray[np.intp]
    rejected: list[tuple[int, float, str]]
    n_missing: int
    score: tuple
    prediction: tuple


def _refine_from(rig: Rig, beacons: BeaconMap, cam_index: NDArray[np.intp], uv: Array, start: Pose,
                 centroid_sigma_px: float, include_calibration: bool, gate_px: float,
                 calibration_covariance: Array | None = None) -> _Candidate | None:
    """Match from ``start`` within ``gate_px``, fit, reject outliers, re-match with a σ-based gate, fit again."""
    cams = list(rig.cameras.values())
    pose = start
    rejected_blobs: dict[int, tuple[float, str]] = {}
    fit: Fit | None = None
    obs: Observations | None = None
    sel = np.zeros(0, dtype=np.intp)
    prev_assign = None
    for _ in range(4):
        pred, front, _, pr = _predict(rig, beacons, pose)
        gate: Array | float = gate_px if fit is None else _sigma_gate(beacons, fit, pr, front.shape)
        assign = _assign(cam_index, uv, pred, front, gate)
        for b in rejected_blobs:
            assign[b] = -1
        new_sel = np.nonzero(assign >= 0)[0]
        if len(new_sel) < 3 or (prev_assign is not None and np.array_equal(assign, prev_assign)):
            break
        prev_assign = assign.copy()
        sel = new_sel
        obs = Observations(cam_index[sel], uv[sel], assign[sel])
        fit = gls_fit(cams, obs, beacons, pose, centroid_sigma_px, include_calibration,
                      calibration_covariance=calibration_covariance)
        # outliers, worst first, while at least four remain (with three nothing can be judged)
        while len(sel) > 3 and fit.mahalanobis.max() > OUTLIER_SIGMA:
            w = int(np.argmax(fit.mahalanobis))
            rejected_blobs[int(sel[w])] = (float(fit.mahalanobis[w]), "outlier")
            sel = np.delete(sel, w)
            obs = Observations(cam_index[sel], uv[sel], assign[sel])
            fit = gls_fit(cams, obs, beacons, fit.pose, centroid_sigma_px, include_calibration,
                          calibration_covariance=calibration_covariance)
        pose = fit.pose
    if fit is None or obs is None:
        return None
    return _finish(rig, beacons, fit, obs, sel, rejected_blobs)


def _sigma_gate(beacons: BeaconMap, fit: Fit, pr: Projection, shape: tuple[int, int]) -> Array:
    """Per predicted beacon (K, N) a gate of REFINE_GATE_SIGMA σ (pose + beacon error), within MIN_GATE_PX..MATCH_GATE_PX."""
    K, N = shape
    cov = pr.J_pose @ fit.covariance @ pr.J_pose.transpose(0, 2, 1)
    cov += (pr.J_beacon @ pr.J_beacon.transpose(0, 2, 1)) * np.tile(beacons.sigma_mm, K)[:, None, None] ** 2
    s = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, -1], 0, None)).reshape(K, N)
    return np.clip(REFINE_GATE_SIGMA * s, MIN_GATE_PX, MATCH_GATE_PX)


def _prediction_covariance(rig: Rig, beacons: BeaconMap, fit: Fit) -> Array:
    """(K, N, 2, 2) px² covariance of every beacon's predicted pixel: pose covariance + beacon survey σ (+ centroid)."""
    _, front, _, pr = _predict(rig, beacons, fit.pose)
    K, N = front.shape
    cov = pr.J_pose @ fit.covariance @ pr.J_pose.transpose(0, 2, 1)
    cov += (pr.J_beacon @ pr.J_beacon.transpose(0, 2, 1)) * np.tile(beacons.sigma_mm, K)[:, None, None] ** 2
    cov += np.eye(2) * 1e-4
    return cov.reshape(K, N, 2, 2)


def _finish(rig: Rig, beacons: BeaconMap, fit: Fit, obs: Observations, sel: NDArray[np.intp],
            rejected_blobs: dict[int, tuple[float, str]]) -> _Candidate:
    pred, front, view, _ = _predict(rig, beacons, fit.pose)
    seen = np.zeros_like(view)
    seen[obs.cam_index, obs.beacon_index] = True
    n_missing = int(np.count_nonzero(view & ~seen))
    rejected = [(b, m, why) for b, (m, why) in rejected_blobs.items()]
    chi2 = float(np.sum(fit.mahalanobis ** 2))
    score = (len(obs), -n_missing, -chi2)
    return _Candidate(fit, obs, sel, rejected, n_missing, score, (pred, front, view))


# --- minimal-set hypotheses -----------------------------------------------------------------

def grunert_p3p(f: Array, P: Array) -> tuple[Array, Array, NDArray[np.intp]]:
    """Central P3P for H hypotheses at once (Grunert 1841, as reviewed by Haralick et al. 1994).

    ``f`` (H, 3, 3) unit rays, ``P`` (H, 3, 3) points (rows). Returns, for every real solution,
    the rotation R (S, 3, 3) and translation t (S, 3) with f_i ∝ R P_i + t, and the hypothesis
    index (S,) it came from.
    """
    a2 = np.sum((P[:, 1] - P[:, 2]) ** 2, -1)
    b2 = np.sum((P[:, 0] - P[:, 2]) ** 2, -1)
    c2 = np.sum((P[:, 0] - P[:, 1]) ** 2, -1)
    ca = np.sum(f[:, 1] * f[:, 2], -1)
    cb = np.sum(f[:, 0] * f[:, 2], -1)
    cg = np.sum(f[:, 0] * f[:, 1], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (a2 - c2) / b2
        p = (a2 + c2) / b2
        A4 = (q - 1) ** 2 - 4 * c2 / b2 * ca**2
        A3 = 4 * (q * (1 - q) * cb - (1 - p) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
        A2 = 2 * (q**2 - 1 + 2 * q**2 * cb**2 + 2 * (b2 - c2) / b2 * ca**2 - 4 * p * ca * cb * cg
                  + 2 * (b2 - a2) / b2 * cg**2)
        A1 = 4 * (-q * (1 + q) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - p) * ca * cg)
        A0 = (1 + q) ** 2 - 4 * a2 / b2 * cg**2
    ok = np.isfinite(A0) & (np.abs(A4) > 1e-12)
    H = len(a2)
    comp = np.zeros((H, 4, 4))
    A4s = np.where(ok, A4, 1.0)
    comp[:, 0, :] = -np.stack([A3, A2, A1, A0], axis=1) / A4s[:, None]
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
    comp[~ok] = np.diag([1.0, 1.0, 1.0], -1)  # roots 0: filtered below
    roots = np.linalg.eigvals(comp)                                      # (H, 4)
    real = (np.abs(roots.imag) < 1e-6 * np.maximum(1.0, np.abs(roots.real))) & ok[:, None]
    hyp, _ = np.nonzero(real)
    v = roots.real[real]
    # polish each root with two Newton steps on the quartic
    c = np.stack([A4, A3, A2, A1, A0], axis=1)[hyp]
    for _ in range(2):
        fv = (((c[:, 0] * v + c[:, 1]) * v + c[:, 2]) * v + c[:, 3]) * v + c[:, 4]
        dfv = ((4 * c[:, 0] * v + 3 * c[:, 1]) * v + 2 * c[:, 2]) * v + c[:, 3]
        v = v - np.where(np.abs(dfv) > 1e-15, fv / np.where(dfv == 0, 1.0, dfv), 0.0)
    qh, cah, cbh, cgh, b2h = q[hyp], ca[hyp], cb[hyp], cg[hyp], b2[hyp]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ((-1 + qh) * v**2 - 2 * qh * cbh * v + 1 + qh) / (2 * (cgh - v * cah))
        s1 = np.sqrt(b2h / (1 + v * v - 2 * v * cbh))
    good = np.isfinite(u) & np.isfinite(s1) & (u > 0) & (v > 0)
    hyp, u, v, s1 = hyp[good], u[good], v[good], s1[good]
    s = np.stack([s1, u * s1, v * s1], axis=1)                          # distances along the rays
    Q = f[hyp] * s[:, :, None]                                          # points in the ray frame
    R, t = kabsch(P[hyp], Q)
    return R, t, hyp


def kabsch(P: Array, Q: Array) -> tuple[Array, Array]:
    """Batched absolute orientation: R (S, 3, 3), t (S, 3) minimising |Q - (R P + t)| over rows."""
    Pc, Qc = P.mean(axis=1), Q.mean(axis=1)
    Hm = np.einsum("sni,snj->sij", P - Pc[:, None], Q - Qc[:, None])
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(np.einsum("sji,skj->sik", Vt, U)))
    D = np.zeros_like(Hm)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("sji,sjk,slk->sil", Vt, D, U)
    t = Qc - np.einsum("sij,sj->si", R, Pc)
    return R, t


def generalised_p3p(c: Array, d: Array, P: Array, starts: Array, iterations: int = 12
                    ) -> tuple[Array, Array, NDArray[np.intp]]:
    """Generalised P3P: three rays from different centres, for T beacon triples at once.

    Rays: centre c_i (3, 3) and unit direction d_i (3, 3), body frame (mm). Points: P (T, 3, 3)
    in the beacon frame. Unknown distances s_i along the rays must give the beacons' mutual
    distances: |c_i + s_i d_i - c_j - s_j d_j|² = |P_i - P_j|² for the three pairs, solved by
    Newton's method from every start in ``starts`` (T, S, 3) or (S, 3) mm; converged, positive,
    distinct roots are kept and the pose follows by absolute orientation (Kabsch) of the three
    points, exact. Returns C_w^b (R, 3, 3), r_wb^w (R, 3) and the triple index (R,).
    """
    T = len(P)
    st = np.broadcast_to(starts, (T,) + np.shape(starts)[-2:]) if np.ndim(starts) == 2 else starts
    S = st.shape[1]
    pairs = ((0, 1), (0, 2), (1, 2))
    D2 = np.stack([np.sum((P[:, i] - P[:, j]) ** 2, -1) for i, j in pairs], axis=1)       # (T, 3)
    s = st.reshape(T * S, 3).astype(float).copy()
    D2 = np.repeat(D2, S, axis=0)
    dd = np.array([d[i] @ d[j] for i, j in pairs])
    e = np.array([c[i] - c[j] for i, j in pairs])                                           # (3, 3)
    ai = np.array([d[i] @ e[k] for k, (i, j) in enumerate(pairs)])
    aj = np.array([d[j] @ e[k] for k, (i, j) in enumerate(pairs)])
    ee = np.sum(e * e, axis=1)
    I = np.array([i for i, _ in pairs])
    Jx = np.array([j for _, j in pairs])
    rows = np.arange(3)
    for _ in range(iterations):
        si, sj = s[:, I], s[:, Jx]
        F = si**2 + sj**2 - 2 * si * sj * dd + 2 * si * ai - 2 * sj * aj + ee - D2
        Jm = np.zeros((len(s), 3, 3))
        Jm[:, rows, I] = 2 * si - 2 * sj * dd + 2 * ai
        Jm[:, rows, Jx] = 2 * sj - 2 * si * dd - 2 * aj
        det = np.linalg.det(Jm)
        good = np.abs(det) > 1e-9
        step = np.zeros_like(s)
        step[good] = np.linalg.solve(Jm[good], F[good][..., None])[..., 0]
        s = s - np.clip(step, -500.0, 500.0)
    si, sj = s[:, I], s[:, Jx]
    F = si**2 + sj**2 - 2 * si * sj * dd + 2 * si * ai - 2 * sj * aj + ee - D2
    ok = np.all(np.abs(F) < 1e-6 * np.maximum(D2, 1.0), axis=1) & np.all(s > 1.0, axis=1)
    idx = np.nonzero(ok)[0]
    tri = idx // S
    # distinct roots per triple
    key = np.c_[tri, np.round(s[idx] / 0.01)]
    _, first = np.unique(key, axis=0, return_index=True)
    idx, tri = idx[first], tri[first]
    Q = c[None] + s[idx][:, :, None] * d[None]                                             # body frame points
    R, t = kabsch(P[tri], Q)                                                                # Q = R P + t
    return R, -np.einsum("sji,sj->si", R, t), tri


def _batch_rotvec(v: Array) -> Array:
    th = np.linalg.norm(v, axis=1)
    k = v / np.where(th > 1e-15, th, 1.0)[:, None]
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _blob_triples(cam_index: NDArray[np.intp], max_triples: int) -> list[tuple[int, int, int]]:
    """Up to ``max_triples`` triples of blobs: spread over the most cameras first (better conditioned),
    and among those each next one sharing the fewest blobs with the ones already taken, so a
    stray blob cannot sit in every triple."""
    triples = list(itertools.combinations(range(len(cam_index)), 3))
    spread = {t: len({int(cam_index[i]) for i in t}) for t in triples}
    used = np.zeros(len(cam_index), dtype=int)
    out: list[tuple[int, int, int]] = []
    while triples and len(out) < max_triples:
        best = min(triples, key=lambda t: (-spread[t], int(used[list(t)].sum()), t))
        out.append(best)
        triples.remove(best)
        used[list(best)] += 1
    return out


def search_hypotheses(rig: Rig, beacons: BeaconMap, cam_index: NDArray[np.intp], uv: Array,
                      max_triples: int = 12, keep: int = 16, max_tilt_deg: float | None = None,
                      prior: Pose | None = None, prior_cov: Array | None = None,
                      prior_gate: float | None = None, keep_unconstrained: int = 4) -> tuple[list[Pose], int]:
    """Candidate poses from minimal sets (three blobs x every ordered beacon triple), best first.

    At most ``max_triples`` triples of blobs (6 when there are six blobs or more) are tried.
    ``max_tilt_deg``: drop poses whose body Z axis leans more than this from the beacon
    frame's Z (a body known to stand upright, as on the turntable). ``prior``, ``prior_cov``
    (6, 6: rad², mm²) and ``prior_gate``: up to ``keep`` poses within ``prior_gate``
    (Mahalanobis) of the prior, those explaining the most blobs first and among them the
    nearest, then up to ``keep_unconstrained`` more that explain the blobs best wherever they
    are (so the caller can tell when the blobs disagree with the prior). With three blobs
    (which any pose explains alike) only the beacon triples the prior allows are tried: each
    blob's ray within the gate's angle (rotation bound + the position bound's parallax) of the
    beacon's direction at the prior. Returns the poses, with distinct blob-to-beacon
    assignments, and the number of hypotheses scored.
    """
    cams = list(rig.cameras.values())
    N = len(beacons)
    rays_n = np.empty((len(uv), 2))
    for k in np.unique(cam_index):
        sel = cam_index == k
        rays_n[sel] = cams[k].camera.normalized_rays(uv[sel])
    rays_b = np.empty((len(uv), 3))
    for m in range(len(uv)):
        f = np.r_[rays_n[m], 1.0]
        rays_b[m] = cams[cam_index[m]].C_k_b @ (f / np.linalg.norm(f))
    perms = np.array(list(itertools.permutations(range(N), 3)), dtype=np.intp)      # (T, 3)
    P = beacons.positions_mm[perms]                                                  # (T, 3, 3)
    scale = float(np.max(np.linalg.norm(beacons.positions_mm[:, None] - beacons.positions_mm[None], axis=-1)))
    grid = np.array(list(itertools.product((0.15, 0.5, 1.2), repeat=3))) * max(scale, 1.0)
    allowed = None
    if prior is not None and prior_cov is not None and prior_gate is not None and len(uv) == 3:
        allowed = _prior_allowed(cams, beacons, cam_index, rays_b, prior, prior_cov, prior_gate)
    poses_C, poses_r = [], []
    for tri in _blob_triples(cam_index, max_triples if len(uv) < 6 else min(max_triples, 6)):
        tri = np.array(tri)
        c = np.stack([cams[cam_index[i]].r_bk_b for i in tri])
        P_tri = P
        if allowed is not None:
            ok_perm = allowed[tri[0], perms[:, 0]] & allowed[tri[1], perms[:, 1]] & allowed[tri[2], perms[:, 2]]
            if not ok_perm.any():
                continue
            P_tri = P[ok_perm]
        C, r, hyp = generalised_p3p(c, rays_b[tri], P_tri, grid)
        if len(hyp) == 0:
            continue
        ok = np.ones(len(C), bool)
        if max_tilt_deg is not None:
            ok &= C[:, 2, 2] >= np.cos(np.radians(max_tilt_deg))     # body Z in the beacon frame: row 3 of C_w^b
        poses_C.append(C[ok])
        poses_r.append(r[ok])
    if not poses_C:
        return [], 0
    C = np.concatenate(poses_C)
    r = np.concatenate(poses_r)
    scored = len(C)
    if scored == 0:
        return [], 0
    # score every candidate: blobs explained within the gate, beacons in view not seen
    K = len(cams)
    explained = np.zeros(len(C), dtype=int)
    missing = np.zeros(len(C), dtype=int)
    dist_sum = np.zeros(len(C))
    assign = np.full((len(C), len(uv)), -1, dtype=np.intp)
    for k, rc in enumerate(cams):
        q = np.einsum("sij,snj->sni", C, beacons.positions_mm[None] - r[:, None, :])
        pk = (q - rc.r_bk_b) @ rc.C_b_k.T                                        # (S, N, 3)
        Z = pk[..., 2]
        front = Z > 1.0
        Zs = np.where(front, Z, 1.0)
        u, v, _ = distort(rc.camera, pk[..., 0] / Zs, pk[..., 1] / Zs)
        pred = np.stack([u, v], axis=-1)                                         # (S, N, 2)
        inview = front & rc.camera.inside(pred.reshape(-1, 2), IN_VIEW_MARGIN_PX).reshape(front.shape)
        sel = np.nonzero(cam_index == k)[0]
        near = np.zeros(front.shape, bool)
        if len(sel):
            d = np.linalg.norm(uv[sel][None, :, None, :] - pred[:, None, :, :], axis=-1)   # (S, m, N)
            d = np.where(front[:, None, :], d, np.inf)
            best = np.argmin(d, axis=2)
            dmin = np.take_along_axis(d, best[..., None], axis=2)[..., 0]
            hit = dmin < MATCH_GATE_PX
            explained += hit.sum(axis=1)
            dist_sum += np.where(hit, dmin, 0.0).sum(axis=1)
            assign[:, sel] = np.where(hit, best, -1)
            near = np.any(np.where(front[:, None, :], d, np.inf) < MATCH_GATE_PX, axis=1)
        missing += np.count_nonzero(inview & ~near, axis=1)
    blob_order = np.lexsort((dist_sum, missing, -explained))
    out: list[Pose] = []
    seen: dict[tuple, list[Pose]] = {}

    def take(order: NDArray[np.intp], limit: int) -> None:
        n = 0
        for s in order:
            key = tuple(assign[s])
            pose = Pose(C[s], r[s])
            same = seen.setdefault(key, [])
            # the same assignment may come with another root of the P3P: keep distinct poses
            if any(_pose_distance(pose, q)[0] < 0.2 and _pose_distance(pose, q)[1] < 2.0 for q in same):
                continue
            same.append(pose)
            out.append(pose)
            n += 1
            if n >= limit:
                break

    if prior is not None and prior_cov is not None:
        d = _batch_prior_distance(C, r, prior, prior_cov)
        order = np.lexsort((dist_sum, d, missing, -explained))
        if prior_gate is not None:
            order = order[d[order] <= prior_gate]
        take(order, keep)
        take(blob_order, keep_unconstrained)
    else:
        take(blob_order, keep)
    return out, scored


def _prior_allowed(cams: list[RigCamera], beacons: BeaconMap, cam_index: NDArray[np.intp], rays_b: Array,
                   prior: Pose, prior_cov: Array, gate: float) -> NDArray[np.bool_]:
    """(M, N): may blob m be beacon n for a pose within ``gate`` (Mahalanobis) of the prior?

    Within the gate the attitude is at most gate·σ_rot from the prior's and O_b at most
    gate·σ_pos from its position (σ: the largest of the block's eigenvalues): the blob's ray
    (body frame, from its camera's centre) must then lie within that angle plus the parallax
    of that shift of the beacon's direction at the prior. A necessary test: it only prunes.
    """
    rot = gate * np.sqrt(max(np.linalg.eigvalsh(prior_cov[:3, :3]).max(), 0.0))
    pos = gate * np.sqrt(max(np.linalg.eigvalsh(prior_cov[3:, 3:]).max(), 0.0))
    centres = np.stack([cams[k].r_bk_b for k in cam_index])                              # (M, 3) body
    q = (beacons.positions_mm - prior.r_wb_w) @ prior.C_w_b.T                            # (N, 3) body
    v = q[None, :, :] - centres[:, None, :]                                              # (M, N, 3)
    dist = np.linalg.norm(v, axis=-1)
    cosang = np.einsum("mnj,mj->mn", v, rays_b) / np.maximum(dist, 1e-9)
    ang = np.arccos(np.clip(cosang, -1.0, 1.0))
    parallax = np.where(dist > pos, np.arcsin(np.clip(pos / np.maximum(dist, 1e-9), 0.0, 1.0)), np.pi)
    return ang <= rot + parallax + np.radians(1.0)


def _batch_prior_distance(C: Array, r: Array, prior: Pose, prior_cov: Array) -> Array:
    """Mahalanobis distances (S,) of poses C_w^b (S, 3, 3), r_wb^w (S, 3) from ``prior`` under ``prior_cov`` (6, 6)."""
    d = np.concatenate([_batch_matrix_to_rotvec(C @ prior.C_w_b.T), r - prior.r_wb_w], axis=1)
    W = np.linalg.inv(prior_cov)
    return np.sqrt(np.clip(np.einsum("si,ij,sj->s", d, W, d), 0.0, None))


def _batch_matrix_to_rotvec(R: Array) -> Array:
    """Rotation vectors (S, 3) rad of rotation matrices (S, 3, 3) (angle in [0, π])."""
    tr = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(tr)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sin(th)
    out = np.where((s > 1e-6)[:, None], w * (th / np.where(s > 1e-6, 2.0 * s, 1.0))[:, None], 0.5 * w)
    near_pi = th > np.pi - 1e-3
    for i in np.nonzero(near_pi)[0]:
        out[i] = matrix_to_rotvec(R[i])
    return out


# --- the entry point -----------------------------------------------------------------------------

AMBIGUITY_SIGMA = 3.0
"""Two poses that explain the blobs equally well are distinct solutions (ambiguity) when they lie
more than this many σ apart (Mahalanobis, with the pose covariance of the better one)."""
PRIOR_SIGMA_DEG = 5.0
"""Default 1σ (deg, about each body axis) of a prior attitude: covers a turntable whose zero is not the beacon frame's."""
PRIOR_SIGMA_MM = 50.0
"""Default 1σ (mm, per axis) of a prior position."""
PRIOR_GATE_SIGMA = 4.0
"""A pose farther than this (Mahalanobis, prior and pose covariance) from the prior is never returned."""
AMBIGUITY_CHI2 = 9.21
"""Two distinct hypotheses are ambiguous when their scores (χ² of the fit + squared Mahalanobis distance
to the prior + MISSING_CHI2 per beacon predicted in view and not seen) differ by less than this (odds 100:1)."""
MISSING_CHI2 = 16.0
"""Score cost of a beacon a hypothesis predicts in view that no blob shows (as a 4σ misfit)."""


def prior_covariance(sigma_deg: float = PRIOR_SIGMA_DEG, sigma_mm: float = PRIOR_SIGMA_MM) -> Array:
    """(6, 6) covariance of a prior pose: δ about the body axes (rad², isotropic) then O_b (mm²)."""
    if not (np.isfinite(sigma_deg) and np.isfinite(sigma_mm) and sigma_deg > 0 and sigma_mm > 0):
        raise NavigationError(f"prior 1σ must be finite and > 0, got {sigma_deg} deg and {sigma_mm} mm")
    return np.diag(np.r_[np.full(3, np.radians(sigma_deg) ** 2), np.full(3, float(sigma_mm) ** 2)])


def prior_distance(pose: Pose, prior: Pose, prior_cov: Array, pose_cov: Array | None = None) -> float:
    """Mahalanobis distance of ``pose`` from ``prior`` under prior_cov (+ pose_cov), both (6, 6) rad², mm²."""
    S = prior_cov if pose_cov is None else prior_cov + pose_cov
    d = np.r_[matrix_to_rotvec(pose.C_w_b @ prior.C_w_b.T), pose.r_wb_w - prior.r_wb_w]
    return float(np.sqrt(max(d @ np.linalg.solve(S, d), 0.0)))


def _separation(pose: Pose, fit: Fit) -> float:
    """Mahalanobis distance of ``pose`` from a fit's pose, with the fit's covariance."""
    d = np.r_[matrix_to_rotvec(pose.C_w_b @ fit.pose.C_w_b.T), pose.r_wb_w - fit.pose.r_wb_w]
    try:
        return float(np.sqrt(max(d @ np.linalg.solve(fit.covariance, d), 0.0)))
    except np.linalg.LinAlgError:
        return float("inf")


def _pose_distance(a: Pose, b: Pose) -> tuple[float, float]:
    """Rotation angle (deg) and distance (mm) between two poses."""
    ang = float(np.degrees(np.linalg.norm(matrix_to_rotvec(a.C_w_b @ b.C_w_b.T))))
    return ang, float(np.linalg.norm(a.r_wb_w - b.r_wb_w))


@dataclass
class _Scored:
    """A refined hypothesis with its score terms."""

    cand: _Candidate
    fit_chi2: float
    """χ² of the fit plus MISSING_CHI2 per beacon in view unseen (what the blobs say)."""
    prior_d: float
    """Mahalanobis distance to the prior (0 without one)."""

    @property
    def score(self) -> float:
        return self.fit_chi2 + self.prior_d ** 2

    @property
    def explained(self) -> int:
        return len(self.cand.obs)


def _describe(s: _Scored, beacons: BeaconMap, rig: Rig, prior: Pose | None) -> str:
    e = matrix_to_euler213(s.cand.fit.pose.C_w_b)
    p = s.cand.fit.pose.r_wb_w
    used = {}
    for k, n in zip(s.cand.obs.cam_index, s.cand.obs.beacon_index):
        used.setdefault(rig.ids[int(k)], []).append(beacons.ids[int(n)])
    text = (f"Euler ({e[0]:.1f}, {e[1]:.1f}, {e[2]:.1f})° at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm with beacons "
            + " ".join(f"{k}:{','.join(v)}" for k, v in sorted(used.items())))
    if prior is not None:
        text += f", {s.prior_d:.1f}σ from the prior"
    return text


def _scored_json(s: _Scored, beacons: BeaconMap, rig: Rig) -> dict:
    used: dict[str, list[str]] = {}
    for k, n in zip(s.cand.obs.cam_index, s.cand.obs.beacon_index):
        used.setdefault(rig.ids[int(k)], []).append(beacons.ids[int(n)])
    return {**_pose_json(s.cand.fit.pose), "beacons": used, "prior_sigma": round(s.prior_d, 2),
            "beacons_unseen": s.cand.n_missing}


def navigate(detections: Mapping[str, ArrayLike], rig: Rig, beacons: BeaconMap, *, prior: Pose | None = None,
             prior_sigma_deg: float = PRIOR_SIGMA_DEG, prior_sigma_mm: float = PRIOR_SIGMA_MM,
             centroid_sigma_px: float = 0.05, include_calibration: bool = True, fallback_to_prior: bool = True,
             gate_px: float = MATCH_GATE_PX, nominal_euler_deg: ArrayLike | None = None,
             max_tilt_deg: float | None = None, calibration_covariance: ArrayLike | None = None) -> NavigationResult:
    """The body's pose from blob centroids per camera (camera id -> (n, 2) px), beacons identified automatically.

    Every hypothesis comes from the minimal-set search (with a prior: only poses within the
    prior's gate) and from matching at the prior itself; each is refined (outliers beyond
    OUTLIER_SIGMA of the centroid and survey σ rejected) and scored: the most blobs explained
    first (consensus), then χ² of the fit + MISSING_CHI2 per beacon in view unseen + the
    squared Mahalanobis distance to the prior (``prior_sigma_deg`` about each body axis,
    ``prior_sigma_mm`` per axis).

    Refusals (NavigationRefused): ``too_few`` (fewer than three beacons identified; with a
    prior and ``fallback_to_prior`` the prior comes back instead, ``source="prior"``);
    ``ambiguous`` (two distinct poses within AMBIGUITY_CHI2 of each other's score, both named
    in the message and ``details["poses"]``); ``prior_mismatch`` (no pose within
    PRIOR_GATE_SIGMA of the prior explains the blobs as well as one outside it: a pose beyond
    the gate is never returned). ``max_tilt_deg``: only poses whose body Z axis is within this
    angle of the beacon frame's Z. ``calibration_covariance``: a full covariance of the
    calibration (see ``calibration_covariance_blocks``), used instead of the result's 1σ.
    """
    cam_index, uv, local = _flatten(detections, rig)
    seen = {cid: int(np.count_nonzero(cam_index == rig.ids.index(cid))) for cid in detections}
    prior_cov = prior_covariance(prior_sigma_deg, prior_sigma_mm) if prior is not None else None
    cal_cov = _check_calibration_covariance(rig, calibration_covariance)

    def too_few(n: int) -> NavigationResult:
        if prior is not None and fallback_to_prior:
            return _prior_result(rig, prior, seen, nominal_euler_deg)
        raise NavigationRefused(
            f"{'only ' + str(len(uv)) + ' blobs' if len(uv) < 3 else 'no consistent set of three beacons'} "
            f"({', '.join(f'{k}: {v}' for k, v in seen.items()) or 'no camera'}); a pose needs three beacons "
            "in total, over any cameras" + ("" if prior is not None else "; give a prior pose to get it back, "
                                             "marked as such"), "too_few", seen, {"identified": n})

    if len(uv) < 3:
        return too_few(0)
    refine = lambda start: _refine_from(rig, beacons, cam_index, uv, start, centroid_sigma_px,  # noqa: E731
                                        include_calibration, gate_px, cal_cov)
    starts, hypotheses = search_hypotheses(rig, beacons, cam_index, uv, max_tilt_deg=max_tilt_deg, prior=prior,
                                           prior_cov=prior_cov,
                                           prior_gate=None if prior is None else 1.5 * PRIOR_GATE_SIGMA)
    cands = [c for c in (refine(s) for s in starts) if c is not None]
    from_prior = refine(prior) if prior is not None else None
    if from_prior is not None:
        cands.append(from_prior)
    if max_tilt_deg is not None:
        cands = [c for c in cands if c.fit.pose.C_w_b[2, 2] >= np.cos(np.radians(max_tilt_deg))]
    cands = [c for c in cands if len(c.obs) >= 3]
    if not cands:
        return too_few(0)
    scored = []
    for c in cands:
        d = 0.0 if prior is None else prior_distance(c.fit.pose, prior, prior_cov, c.fit.covariance)
        scored.append(_Scored(c, float(np.sum(c.fit.mahalanobis ** 2)) + MISSING_CHI2 * c.n_missing, d))
    gated = [s for s in scored if s.prior_d <= PRIOR_GATE_SIGMA]
    outside = [s for s in scored if s.prior_d > PRIOR_GATE_SIGMA]
    if not gated:
        near = min(outside, key=lambda s: s.prior_d)
        raise NavigationRefused(
            f"prior mismatch: no pose within {PRIOR_GATE_SIGMA:g}σ of the prior ({prior_sigma_deg:g}°, "
            f"{prior_sigma_mm:g} mm) explains the blobs; the nearest that does is {_describe(near, beacons, rig, prior)}"
            "; check the prior or give its true uncertainty", "prior_mismatch", seen,
            {"poses": [_scored_json(near, beacons, rig)]})
    n_best = max(s.explained for s in gated)
    # equal scores (the same assignment reached from several starts): fewest rejections, then the search's first
    top = sorted((s for s in gated if s.explained == n_best),
                 key=lambda s: (round(s.score, 3), len(s.cand.rejected)))
    best = top[0]
    # the blobs themselves prefer a pose outside the gate: more of them explained, or clearly better
    better_out = [s for s in outside if s.explained > n_best
                  or (s.explained == n_best and s.fit_chi2 < best.fit_chi2 - AMBIGUITY_CHI2)]
    if better_out:
        o = min(better_out, key=lambda s: (-s.explained, s.fit_chi2))
        raise NavigationRefused(
            f"prior mismatch: the blobs are explained better ({o.explained} blobs, χ² {o.fit_chi2:.1f}) by "
            f"{_describe(o, beacons, rig, prior)}, beyond the {PRIOR_GATE_SIGMA:g}σ gate, than by any pose within it "
            f"({best.explained} blobs, χ² {best.fit_chi2:.1f}); check the prior", "prior_mismatch", seen,
            {"poses": [_scored_json(best, beacons, rig), _scored_json(o, beacons, rig)]})
    for other in top[1:]:
        if other.score - best.score >= AMBIGUITY_CHI2:
            break
        if _separation(other.cand.fit.pose, best.cand.fit) > AMBIGUITY_SIGMA:
            ang, dist = _pose_distance(other.cand.fit.pose, best.cand.fit.pose)
            raise NavigationRefused(
                f"ambiguous: two poses explain the {best.explained} blobs equally well "
                f"({ang:.1f}° and {dist:.0f} mm apart): {_describe(best, beacons, rig, prior)}; and "
                f"{_describe(other, beacons, rig, prior)}; "
                + ("give a tighter prior or more beacons" if prior is not None else
                   "give a prior pose, --max-tilt-deg or more beacons"), "ambiguous", seen,
                {"poses": [_scored_json(best, beacons, rig), _scored_json(other, beacons, rig)]})
    matching = "prior" if prior is not None else "search"
    return _result(rig, beacons, best.cand, cam_index, uv, local, matching, hypotheses, nominal_euler_deg)


def _pose_json(p: Pose) -> dict:
    return {"euler_213_deg": [float(x) for x in matrix_to_euler213(p.C_w_b)],
            "position_mm": [float(x) for x in p.r_wb_w]}


def _prior_result(rig: Rig, prior: Pose, seen: dict[str, int], nominal: ArrayLike | None) -> NavigationResult:
    nan3 = np.full(3, np.nan)
    return NavigationResult(pose=prior, euler_213_deg=prior.euler_213_deg(nominal), position_mm=prior.r_wb_w.copy(),
                            covariance=np.full((6, 6), np.nan), sigma_euler_213_deg=nan3, sigma_rotation_deg=nan3,
                            sigma_position_mm=nan3, beacons={cid: [] for cid in seen}, rms_px=float("nan"),
                            source="prior")


def _result(rig: Rig, beacons: BeaconMap, cand: _Candidate, cam_index: NDArray[np.intp], uv: Array,
            local: list[int], matching: str, hypotheses: int, nominal: ArrayLike | None) -> NavigationResult:
    ids = rig.ids
    fit, obs = cand.fit, cand.obs
    pose = fit.pose
    used: dict[str, list[str]] = {}
    residuals: dict[str, list[list[float]]] = {}
    for m in range(len(obs)):
        cid = ids[obs.cam_index[m]]
        used.setdefault(cid, []).append(beacons.ids[obs.beacon_index[m]])
        residuals.setdefault(cid, []).append([float(x) for x in fit.residuals_px[m]])
    for cid in {ids[k] for k in cam_index}:
        used.setdefault(cid, [])
    pred, front, view = cand.prediction
    matched = set(int(b) for b in cand.blob_ids)
    rejected = []
    for b, maha, why in cand.rejected:
        k = int(cam_index[b])
        d = np.linalg.norm(pred[k] - uv[b], axis=1)
        d = np.where(front[k], d, np.inf)
        n = int(np.argmin(d))
        rejected.append({"camera": ids[k], "blob": int(local[b]), "uv": [float(x) for x in uv[b]],
                         "beacon": beacons.ids[n] if np.isfinite(d[n]) else None,
                         "mahalanobis": round(maha, 2), "reason": why})
    # a blob no beacon explains, near a beacon predicted in view and not matched, is most likely that
    # beacon off its surveyed position: reported as rejected (with its Mahalanobis distance) not as stray
    matched_pairs = {(int(k), int(n)) for k, n in zip(obs.cam_index, obs.beacon_index)}
    prediction_cov = _prediction_covariance(rig, beacons, fit)
    unidentified = []
    for b in range(len(uv)):
        if b in matched or b in {r[0] for r in cand.rejected}:
            continue
        k = int(cam_index[b])
        free = np.array([view[k, n] and (k, n) not in matched_pairs for n in range(len(beacons))])
        d = np.where(free, np.linalg.norm(pred[k] - uv[b], axis=1), np.inf)
        n = int(np.argmin(d))
        if np.isfinite(d[n]) and d[n] < OFF_POSITION_PX:
            e = uv[b] - pred[k, n]
            m = float(np.sqrt(max(e @ np.linalg.solve(prediction_cov[k, n], e), 0.0)))
            rejected.append({"camera": ids[k], "blob": int(local[b]), "uv": [float(x) for x in uv[b]],
                             "beacon": beacons.ids[n], "mahalanobis": round(m, 2),
                             "reason": f"{d[n]:.0f} px from its prediction (beacon off its surveyed position?)"})
            matched_pairs.add((k, n))
        else:
            unidentified.append({"camera": ids[k], "blob": int(local[b]), "uv": [float(x) for x in uv[b]]})
    seen_pairs = {(int(k), int(n)) for k, n in zip(obs.cam_index, obs.beacon_index)}
    seen_pairs |= {(ids.index(r["camera"]), beacons.index(r["beacon"])) for r in rejected if r["beacon"] is not None}
    missing = [{"camera": ids[k], "beacon": beacons.ids[n], "uv": [float(x) for x in pred[k, n]]}
               for k in range(len(ids)) for n in range(len(beacons)) if view[k, n] and (k, n) not in seen_pairs]
    cov = fit.covariance
    e = pose.euler_213_deg(nominal)
    rms = float(np.sqrt(np.mean(fit.residuals_px ** 2)))
    return NavigationResult(
        pose=pose, euler_213_deg=e, position_mm=pose.r_wb_w.copy(), covariance=cov,
        sigma_euler_213_deg=euler213_sigma_deg(pose.C_w_b, cov[:3, :3], e),
        sigma_rotation_deg=np.degrees(np.sqrt(np.clip(np.diag(cov[:3, :3]), 0, None))),
        sigma_position_mm=np.sqrt(np.clip(np.diag(cov[3:, 3:]), 0, None)),
        beacons=used, rms_px=rms, matching=matching, rejected=rejected, missing=missing, unidentified=unidentified,
        hypotheses=hypotheses, residuals_px=residuals)


def error_table(errors: ArrayLike) -> dict[str, list[float]]:
    """The paper's Table 5 from pose errors (n, 6: φ, θ, ψ deg, x, y, z mm): mean and SD (n - 1) per axis."""
    e = np.asarray(errors, dtype=float).reshape(-1, 6)
    n = len(e)
    mean = e.mean(axis=0) if n else np.full(6, np.nan)
    sd = e.std(axis=0, ddof=1) if n > 1 else np.full(6, np.nan)
    return {"mean": [float(x) for x in mean], "sd": [float(x) for x in sd], "n": n}


def predicted_covariance(rig: Rig, beacons: BeaconMap, pose: Pose, visible: Mapping[str, Iterable[object]],
                         centroid_sigma_px: float = 0.05, include_calibration: bool = False,
                         calibration_covariance: ArrayLike | None = None) -> Array:
    """The pose covariance (6, 6: δ rad, O_b mm) the solver would report for beacons ``visible`` per camera.

    No images: the observations sit at their predictions. For layout design and propagation.
    ``calibration_covariance`` (with ``include_calibration``): a full covariance of the
    calibration, layout as ``calibration_covariance_blocks``, instead of the cameras' 1σ.
    """
    ids = rig.ids
    cam_index, b_index = [], []
    for cid, bs in visible.items():
        for b in bs:
            cam_index.append(ids.index(cid))
            b_index.append(beacons.index(b))
    if len(cam_index) < 3:
        raise NavigationRefused("fewer than three beacons", "too_few")
    cams = list(rig.cameras.values())
    ci, bi = np.array(cam_index, dtype=np.intp), np.array(b_index, dtype=np.intp)
    proj = project_observations(cams, ci, beacons.positions_mm[bi], pose)
    obs = Observations(ci, proj.uv, bi)
    full = _check_calibration_covariance(rig, calibration_covariance)
    if include_calibration and full is not None:
        S = observation_covariance(proj, obs, beacons, centroid_sigma_px, None)
        S = S + calibration_full_term(cams, obs, beacons.positions_mm[bi], pose, full)
    else:
        cal = _calibration_terms(cams, obs, beacons.positions_mm[bi], pose) if include_calibration else None
        S = observation_covariance(proj, obs, beacons, centroid_sigma_px, cal)
    J = proj.J_pose.reshape(-1, 6)
    info = J.T @ np.linalg.solve(S, J)
    if np.linalg.cond(info) > 1e14:   # e.g. three beacons on one line of sight: the pose is not determined
        return np.diag(np.full(6, np.inf))
    return np.linalg.inv(info)


def visible_beacons(rig: Rig, beacons: BeaconMap, pose: Pose, margin_px: float = 0.0,
                    max_range_mm: float | None = None) -> dict[str, list[str]]:
    """Which beacons each camera sees at ``pose`` (in front and inside the image with ``margin_px``)."""
    out = {}
    for cid, (uv, front) in project_all(rig, beacons, pose).items():
        ok = front & rig.cameras[cid].camera.inside(uv, margin_px)
        out[cid] = [beacons.ids[n] for n in np.nonzero(ok)[0]]
    return out


__all__ = [
    "BeaconMap", "NavigationError", "NavigationRefused", "NavigationResult", "Pose", "Rig", "RigCamera",
    "AMBIGUITY_CHI2", "PRIOR_GATE_SIGMA", "PRIOR_SIGMA_DEG", "PRIOR_SIGMA_MM", "calibration_covariance_blocks",
    "calibration_full_term", "diagonal_calibration_covariance", "finite_json", "prior_covariance", "prior_distance",
    "beacons_csv", "error_table", "generalised_p3p", "grunert_p3p", "gls_fit", "load_beacons_csv", "navigate", "parse_beacons_csv",
    "calibration_terms", "observation_covariance", "predicted_covariance", "project_all", "search_hypotheses", "visible_beacons",
]
