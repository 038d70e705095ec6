"""Frames, rotations and Euler angles exactly as ../shared/design/CONVENTIONS.md fixes them.

Symbols: ``C_a_b`` is the rotation C_a^b that maps coordinates in frame a to frame b
(v^b = C_a^b v^a); ``r_ij_k`` is the vector from O_i to O_j expressed in frame k.
Frames: w (board/world), t (turntable base), b (body), and the OpenCV camera frames.

Angles are radians inside this module's ``*_rad`` helpers and degrees everywhere
else, lengths are millimetres.
"""

from __future__ import annotations

from enum import Enum

import numpy as np
from numpy.typing import ArrayLike, NDArray

Mat3 = NDArray[np.float64]
Vec3 = NDArray[np.float64]


# --- elementary rotations -----------------------------------------------------------

def Rx(angle_deg: float) -> Mat3:
    """Active rotation about X by ``angle_deg``: the turntable's auxiliary axis (CONVENTIONS.md)."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def Rz(angle_deg: float) -> Mat3:
    """Active rotation about Z by ``angle_deg``: the turntable's main axis (paper eq. A5)."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R1(phi_deg: float) -> Mat3:
    """Frame rotation about axis 1 (X) used by the paper's 2-1-3 Euler angles."""
    a = np.radians(phi_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def R2(theta_deg: float) -> Mat3:
    """Frame rotation about axis 2 (Y) used by the paper's 2-1-3 Euler angles."""
    a = np.radians(theta_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def R3(psi_deg: float) -> Mat3:
    """Frame rotation about axis 3 (Z) used by the paper's 2-1-3 Euler angles."""
    a = np.radians(psi_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


# --- Euler 2-1-3 ----------------------------------------------------------------------

def euler213_to_matrix(euler_deg: ArrayLike) -> Mat3:
    """C = R3(psi) R1(phi) R2(theta) for Euler angles (phi, theta, psi) in degrees (paper eq. 9)."""
    phi, theta, psi = np.asarray(euler_deg, dtype=float)
    return R3(psi) @ R1(phi) @ R2(theta)


def _wrap180(angle_deg: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """Wrap degrees into (-180, 180]."""
    a = np.asarray(angle_deg, dtype=float)
    return 180.0 - np.mod(180.0 - a, 360.0)


def matrix_to_euler213_branches(C: ArrayLike) -> tuple[Vec3, Vec3]:
    """Both (phi, theta, psi) branches, degrees, that give ``C`` = R3(psi) R1(phi) R2(theta).

    The first has |phi| <= 90°, the second |phi| >= 90°. From eq. (9):
    r32 = -sin phi, r31 = cos phi sin theta, r33 = cos phi cos theta,
    r12 = sin psi cos phi, r22 = cos psi cos phi.
    """
    C = np.asarray(C, dtype=float)
    phi = np.degrees(np.arcsin(np.clip(-C[2, 1], -1.0, 1.0)))
    if np.hypot(C[2, 0], C[2, 2]) < 1e-12:
        # Gimbal lock (phi = ±90°): only psi - theta (phi = +90°) or psi + theta (phi = -90°)
        # is defined; report theta = 0 and that combination as psi, from r11 and r21.
        theta = 0.0
        psi = np.degrees(np.arctan2(-C[1, 0], C[0, 0]))
    else:
        theta = np.degrees(np.arctan2(C[2, 0], C[2, 2]))
        psi = np.degrees(np.arctan2(C[0, 1], C[1, 1]))
    first = np.array([phi, theta, psi])
    second = _wrap180(np.array([180.0 - phi, theta + 180.0, psi + 180.0]))
    return first, second


def matrix_to_euler213(C: ArrayLike, nominal_deg: ArrayLike | None = None) -> Vec3:
    """Euler 2-1-3 angles (phi, theta, psi) in degrees of ``C``, on the branch nearest ``nominal_deg``.

    Without a nominal, the branch with |phi| <= 90° is returned. Near phi = ±90° (gimbal
    lock, camera Y) theta and psi are individually ill-conditioned; judge accuracy on
    :func:`rotation_error_body_deg` instead.
    """
    first, second = matrix_to_euler213_branches(C)
    if nominal_deg is None:
        return first
    nominal = np.asarray(nominal_deg, dtype=float)

    def distance(branch: Vec3) -> float:
        return float(np.sum(_wrap180(branch - nominal) ** 2))

    return first if distance(first) <= distance(second) else second


def small_angle_matrix(euler_deg: ArrayLike) -> Mat3:
    """First-order form of euler213_to_matrix (paper eqs. A2/A3): I + [[0, psi, -theta], [-psi, 0, phi], [theta, -phi, 0]]."""
    phi, theta, psi = np.radians(np.asarray(euler_deg, dtype=float))
    return np.array([[1.0, psi, -theta], [-psi, 1.0, phi], [theta, -phi, 1.0]])


# --- rotation vectors and errors ------------------------------------------------------

def skew(v: ArrayLike) -> Mat3:
    """[v]x, the cross-product matrix: skew(a) @ b == cross(a, b)."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_to_matrix(rotvec_rad: ArrayLike) -> Mat3:
    """Rodrigues: exp([v]x) for a rotation vector in radians (Taylor terms below 1e-8 rad)."""
    v = np.asarray(rotvec_rad, dtype=float).ravel()
    theta = float(np.linalg.norm(v))
    K = skew(v)
    if theta < 1e-8:
        a, b = 1.0 - theta**2 / 6.0, 0.5 - theta**2 / 24.0
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta**2
    return np.eye(3) + a * K + b * (K @ K)


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), radians, of rotation matrices (..., 3, 3): the log map, batched.

    Through the unit quaternion (Shepperd's choice of the largest component, as SciPy's
    ``Rotation.from_matrix``, and normalised, so a nearly orthonormal matrix is accepted), accurate
    near 0 (no arccos of a trace) and near π. NumPy only: SciPy's spatial module costs start-up.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    d = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]], axis=1)
    choice = np.argmax(d, axis=1)
    q = np.empty((len(R), 4))                                       # (x, y, z, w)
    for i in range(3):
        m = choice == i
        j, k = (i + 1) % 3, (i + 2) % 3
        Rm = R[m]
        q[m, i] = 1.0 - d[m, 3] + 2.0 * Rm[:, i, i]
        q[m, j] = Rm[:, j, i] + Rm[:, i, j]
        q[m, k] = Rm[:, k, i] + Rm[:, i, k]
        q[m, 3] = Rm[:, k, j] - Rm[:, j, k]
    m = choice == 3
    Rm = R[m]
    q[m, 0] = Rm[:, 2, 1] - Rm[:, 1, 2]
    q[m, 1] = Rm[:, 0, 2] - Rm[:, 2, 0]
    q[m, 2] = Rm[:, 1, 0] - Rm[:, 0, 1]
    q[m, 3] = 1.0 + d[m, 3]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    s = np.linalg.norm(q[:, :3], axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 3])
    small = angle < 1e-3
    safe = np.where(small, 1.0, s)
    scale = np.where(small, 2.0 + angle**2 / 12.0 + 7.0 * angle**4 / 2880.0, angle / safe)
    return (scale[:, None] * q[:, :3]).reshape(shape + (3,))


def matrix_to_rotvec(R: ArrayLike) -> Vec3:
    """Inverse of :func:`rotvec_to_matrix`: the rotation vector (radians) of ``R``.

    Not cv2.Rodrigues: OpenCV returns an exact zero below about 5.7e-4°, which would hide the
    small rotation errors this project measures; :func:`rotation_vectors` keeps them.
    """
    return rotation_vectors(np.asarray(R, dtype=float))


def rotation_error_body_deg(C_est: ArrayLike, C_true: ArrayLike) -> Vec3:
    """Small rotation δ (degrees, about the axes of the target frame) with C_est = exp([δ]x) C_true.

    For C_k^b this is DATASET.md's ``rotation_body_deg``: the error about the body's
    X, Y and Z axes, sound where Euler angles are not.
    """
    return np.degrees(matrix_to_rotvec(np.asarray(C_est) @ np.asarray(C_true).T))


def rotation_angle_deg(C_est: ArrayLike, C_true: ArrayLike) -> float:
    """Angle in degrees of the rotation C_est^T C_true: the total rotation error."""
    return float(np.linalg.norm(rotation_error_body_deg(C_est, C_true)))


def nearest_rotation(M: ArrayLike) -> Mat3:
    """The rotation nearest ``M`` in the Frobenius sense (SVD projection, det +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


# --- turntable kinematics -------------------------------------------------------------

class Kinematics(str, Enum):
    """Which turntable axis carries which: the manifest's ``turntable.kinematics`` key."""

    OUTER_AUX_X = "outer-aux-x/inner-main-z"
    """Default (CONVENTIONS.md): C_b^t = Rx(aux) · Rz(main)."""
    OUTER_MAIN_Z = "outer-main-z/inner-aux-x"
    """Main axis fixed to the base, auxiliary axis on it: C_b^t = Rz(main) · Rx(aux)."""


def Ry(angle_deg: float) -> Mat3:
    """Active rotation about Y by ``angle_deg``: the tilt of a non-orthogonal main axis."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def C_b_t(main_deg: float, aux_deg: float, kinematics: Kinematics | str = Kinematics.OUTER_AUX_X,
          nonorthogonality_deg: float = 0.0) -> Mat3:
    """Body-to-turntable rotation at turntable readings (main about Z_t, aux about X_t), degrees.

    ``nonorthogonality_deg`` ε tilts the main axis away from 90° to the auxiliary axis:
    C_b^t = Rx(aux) Ry(ε) Rz(main) (or Rz(main) Ry(ε) Rx(aux) for the other kinematics).
    """
    k = Kinematics(kinematics)
    N = Ry(nonorthogonality_deg) if nonorthogonality_deg else np.eye(3)
    if k is Kinematics.OUTER_AUX_X:
        return Rx(aux_deg) @ N @ Rz(main_deg)
    return Rz(main_deg) @ N @ Rx(aux_deg)


def camera_pose_in_world(
    C_t_w: Mat3,
    r_wt_w: Vec3,
    C_b_t_now: Mat3,
    mount_height_mm: float,
    C_k_b: Mat3,
    r_bk_b: Vec3,
) -> tuple[Mat3, Vec3]:
    """Camera k's pose in the world while the body sits on the turntable.

    Returns (C_k^w, r_wk^w): C_k^w = C_t^w C_b^t C_k^b and
    r_wk^w = r_wt^w + C_t^w C_b^t (r_tb^b + r_bk^b), with r_tb^b = (0, 0, h).
    """
    C_b_w = C_t_w @ C_b_t_now
    r_tb_b = np.array([0.0, 0.0, mount_height_mm])
    return C_b_w @ C_k_b, np.asarray(r_wt_w, dtype=float) + C_b_w @ (r_tb_b + np.asarray(r_bk_b, dtype=float))


def body_origin_in_world(C_t_w: Mat3, r_wt_w: Vec3, mount_height_mm: float, C_b_t_now: Mat3 | None = None) -> Vec3:
    """r_wb^w = r_wt^w + C_t^w C_b^t (0, 0, h); at the zero pose C_b^t = I."""
    C_bt = np.eye(3) if C_b_t_now is None else C_b_t_now
    return np.asarray(r_wt_w, dtype=float) + C_t_w @ C_bt @ np.array([0.0, 0.0, mount_height_mm])


# --- OpenCV poses ---------------------------------------------------------------------

def pose_to_rvec_tvec(C_k_w: Mat3, r_wk_w: Vec3) -> tuple[Vec3, Vec3]:
    """Camera pose in the world (C_k^w, r_wk^w) to OpenCV's world-to-camera (rvec rad, tvec mm).

    OpenCV: X_cam = R X_world + t, so R = C_w^k = (C_k^w)^T and t = -R r_wk^w.
    """
    R = np.asarray(C_k_w, dtype=float).T
    t = -R @ np.asarray(r_wk_w, dtype=float)
    return matrix_to_rotvec(R), t


def rvec_tvec_to_pose(rvec: ArrayLike, tvec_mm: ArrayLike) -> tuple[Mat3, Vec3]:
    """OpenCV's world-to-camera (rvec rad, tvec mm) to the camera's pose (C_k^w, r_wk^w)."""
    R = rotvec_to_matrix(rvec)
    C_k_w = R.T
    return C_k_w, -C_k_w @ np.asarray(tvec_mm, dtype=float).ravel()


def euler213_sigma_deg(C: ArrayLike, cov_rot_rad2: ArrayLike, nominal_deg: ArrayLike | None = None) -> Vec3:
    """1σ (deg) of the Euler 2-1-3 angles of exp([δ]x) C, to first order, for a covariance of the
    small rotation δ (rad², in the frame C maps to). Central differences on the branch nearest
    ``nominal_deg``; near gimbal lock (φ = ±90°) two of the angles lose meaning and their σ grows
    without bound while the rotation itself stays well determined."""
    C = np.asarray(C, dtype=float)
    base = matrix_to_euler213(C, nominal_deg)
    J = np.empty((3, 3))
    h = 1e-7
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        plus = matrix_to_euler213(rotvec_to_matrix(d) @ C, base)
        minus = matrix_to_euler213(rotvec_to_matrix(-d) @ C, base)
        J[:, j] = ((plus - minus + 180.0) % 360.0 - 180.0) / (2 * h)
    cov = np.asarray(cov_rot_rad2, dtype=float)
    return np.sqrt(np.clip(np.diag(J @ cov @ J.T), 0.0, None))
