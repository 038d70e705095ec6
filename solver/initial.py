"""A closed-form start for the joint estimator, from Zhang's per-view poses and the readings.

No board pre-alignment and no start values from the user: C_t^w comes from the rotation axes
of relative motions (the AX = ZB structure of hand-eye calibration), C_k^b from a chordal
mean over each camera's views, and all translations from one linear least squares with the
gauge. Degrees and mm at the interface; radians inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.dataset import Gauge
from solver.frames import C_b_t, Kinematics, Mat3, Vec3, nearest_rotation, rotation_vectors


class ObservabilityError(ValueError):
    """The frames do not constrain what was asked; the message names the parameter and the remedy."""


@dataclass(frozen=True)
class PoseView:
    """One turntable frame's camera pose from Zhang: C_k^w and r_wk^w (mm), with the readings (deg)."""

    frame_id: str
    camera_id: str
    main_deg: float
    aux_deg: float
    C_k_w: Mat3
    r_wk_w: Vec3


@dataclass
class InitialRig:
    C_t_w: Mat3
    r_wt_w: Vec3
    mount_height_mm: float
    C_k_b: dict[str, Mat3]
    r_bk_b: dict[str, Vec3]


def _turntable_rotation(views: list[PoseView], kinematics: Kinematics) -> Mat3:
    """C_t^w from the axes of relative rotations: axis_w = C_t^w axis_t for every pair of views of a camera.

    All pairs of a camera's views, in one batch (the pairs grow with the square of the views, but
    each costs a few array operations: 34 views a camera are 561 pairs).
    """
    M = np.zeros((3, 3))
    by_camera: dict[str, list[PoseView]] = {}
    for v in views:
        by_camera.setdefault(v.camera_id, []).append(v)
    for cam_views in by_camera.values():
        if len(cam_views) < 2:
            continue
        C_w = np.stack([v.C_k_w for v in cam_views])
        C_t = np.stack([C_b_t(v.main_deg, v.aux_deg, kinematics) for v in cam_views])
        a, b = np.triu_indices(len(cam_views), k=1)
        rel_w = rotation_vectors(C_w[a] @ np.transpose(C_w[b], (0, 2, 1)))
        rel_t = rotation_vectors(C_t[a] @ np.transpose(C_t[b], (0, 2, 1)))
        angle = np.linalg.norm(rel_t, axis=1)
        norm_w = np.linalg.norm(rel_w, axis=1)
        keep = (angle >= np.radians(0.5)) & (norm_w >= np.radians(0.25))
        if keep.any():
            u_w = rel_w[keep] / norm_w[keep, None]
            u_t = rel_t[keep] / angle[keep, None]
            M += np.einsum("p,pi,pj->ij", angle[keep], u_w, u_t)
    s = np.linalg.svd(M, compute_uv=False)
    if s[0] == 0 or s[1] / s[0] < 1e-3:
        raise ObservabilityError(
            "C_t_w: the turntable frames turn about one axis only, so the rotation of the turntable in the "
            "board frame about that axis cannot be told from the cameras' installation; take frames that "
            "turn about both the main (Z_t) and the auxiliary (X_t) axis"
        )
    return nearest_rotation(M)


def initial_rig(views: list[PoseView], gauge: Gauge, camera_ids: list[str],
                kinematics: Kinematics | str = Kinematics.OUTER_AUX_X) -> InitialRig:
    """The rig's extrinsics in closed form from Zhang's per-view poses of the turntable frames."""
    kin = Kinematics(kinematics)
    missing = [c for c in camera_ids if not any(v.camera_id == c for v in views)]
    if missing:
        raise ObservabilityError(
            f"C_k_b, r_bk_b of camera(s) {', '.join(missing)}: no usable turntable frame; take turntable "
            "frames at which those cameras see the board"
        )
    C_t_w = _turntable_rotation(views, kin)
    C_k_b = {}
    for c in camera_ids:
        acc = sum((C_t_w @ C_b_t(v.main_deg, v.aux_deg, kin)).T @ v.C_k_w for v in views if v.camera_id == c)
        C_k_b[c] = nearest_rotation(acc)

    # Translations: r_wk^w(i) = r_wt^w + M_i (r_tb^b + r_bk^b), M_i = C_t^w C_b^t(i), r_tb^b = (0, 0, h).
    caliper = gauge.mount_height_mm is None
    n = 3 + (1 if caliper else 0) + 3 * len(camera_ids)
    rows, rhs = [], []
    for v in views:
        M_i = C_t_w @ C_b_t(v.main_deg, v.aux_deg, kin)
        A = np.zeros((3, n))
        A[:, :3] = np.eye(3)
        k = 3 + (1 if caliper else 0) + 3 * camera_ids.index(v.camera_id)
        A[:, k:k + 3] = M_i
        b = np.asarray(v.r_wk_w, dtype=float).copy()
        if caliper:
            A[:, 3] = M_i[:, 2]
        else:
            b -= M_i[:, 2] * gauge.mount_height_mm
        rows.append(A)
        rhs.append(b)
    if caliper:
        # Body origin's world Z at the zero pose: r_wt_z + C_t^w[2, 2] h = b_z (weighted as exact).
        A = np.zeros((1, n))
        A[0, 2], A[0, 3] = 1e3, 1e3 * C_t_w[2, 2]
        rows.append(A)
        rhs.append(np.array([1e3 * gauge.body_origin_world_z_mm]))
    A_all, b_all = np.vstack(rows), np.concatenate(rhs)
    sol, _, rank, _ = np.linalg.lstsq(A_all, b_all, rcond=None)
    if rank < n:
        raise ObservabilityError(
            "r_wt_w / r_bk_b: the turntable frames leave a translation undetermined; take frames that turn "
            "about both axes"
        )
    h = float(sol[3]) if caliper else float(gauge.mount_height_mm)
    off = 4 if caliper else 3
    r_bk_b = {c: sol[off + 3 * i: off + 3 * i + 3] for i, c in enumerate(camera_ids)}
    return InitialRig(C_t_w=C_t_w, r_wt_w=sol[:3], mount_height_mm=h, C_k_b=C_k_b, r_bk_b=r_bk_b)
