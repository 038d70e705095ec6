"""method=paper: the paper's calibration chain (Sensors 2017, 17, 655, Appendix A), exactly.

The baseline the joint estimator is judged against, faithful including its weaknesses.
Input: the per-view camera poses that Zhang's method gives (C_k^w, r_wk^w; from
``cv2.calibrateCamera``'s rvec/tvec through :func:`solver.frames.rvec_tvec_to_pose`) with the
turntable readings of each view. Output: C_t^w, r_wt^w, r_wb^w (zero pose), C_k^b, r_bk^b, h.
Frames, symbols and Euler 2-1-3 as in ../shared/design/CONVENTIONS.md; degrees and mm at the
interface, radians only inside.

The chain
---------
1. **A.1, eq. A10** — C_t^w (α, β, γ) and C_z^b (φ, θ, ψ) of the reference camera from one
   linear least squares in the six small angles. A view rotated about Z_t alone (aux = 0,
   main = Ω) gives C_z'^w = C_t^w Rz(Ω) C_z^b (A6/A7); one rotated about X_t alone (main = 0,
   aux = ω) gives C_z''^w = C_t^w Rx(ω) C_z^b. With C_t^w and C_z^b in their small-angle forms
   (A2)/(A3), I + a and I + p, and the products a·R·p dropped, C^w - R = a R + R p: every
   entry is linear in the six unknowns. Rows used (s, c of Ω or ω; unknowns α β γ φ θ ψ):

   ====  ==========  ===============================  ================
   pose  entry       row                              right-hand side
   ====  ==========  ===============================  ================
   Ω     C_31        [-s,  c, 0,  0,  1,  0]          C_31
   Ω     C_32        [-c, -s, 0, -1,  0,  0]          C_32
   Ω     C_13        [ 0, -1, 0, -s, -c,  0]          C_13
   Ω     C_23        [ 1,  0, 0,  c, -s,  0]          C_23
   ω     C_12        [ 0, -s,  c, 0,  0,  1]          C_12
   ω     C_13        [ 0, -c, -s, 0, -1,  0]          C_13
   ω     C_21        [ 0,  0, -1, 0, -s, -c]          C_21
   ω     C_31        [ 0,  1,  0, 0,  c, -s]          C_31
   ====  ==========  ===============================  ================

   These are the rows the paper prints in A10 (its right-hand side column is garbled; the
   entries are read off its coefficient rows, and agree with A8 and with A9 once A9's [3,2]
   entry is read with ω for the misprinted Ω). They are exactly the entries where R itself is
   zero, which is why the paper can put C^w's entries straight on the right. This is the
   default, ``a10_entries="paper"``, the faithful choice.

   Independence: R^T (C^w - R) = R^T a R + p is skew to first order, so for a Z_t view entries
   13 and 23 are fixed by 31 and 32 ((C13, C23) = -Rz(Ω)(C31, C32)), and for an X_t view 21
   and 31 by 12 and 13. The paper's four rows per view have rank 2 (the other two repeat them
   with independent noise). The remaining entries (11, 12, 21, 22 for Ω: γ + ψ; 22, 23, 32, 33
   for ω: α + φ; 33 resp. 11 carry nothing) add one rank each, only in those sums;
   ``a10_entries="all"`` adds them with right-hand side C - R.

   What is minimal: Z_t views give (α, β, φ, θ) only from >= 2 distinct Ω (mod 360°; the zero
   pose counts as Ω = 0); γ and ψ enter only through the X_t rows and separate only with a
   view at ω ≠ 0 (mod 180°) (or views at both 0° and 180°). So three views: the zero pose, one
   Ω ≠ 0 and one ω ≠ 0. A view at the zero pose is a rotation about both axes by 0 and gives
   both its A8 and its A9 rows. Views of the reference camera with both axes turned are not
   used by A10 (the paper derives no rows for them); they are used by A15.

   The solved small angles are then taken as the Euler 2-1-3 angles of C_t^w and C_z^b
   (:func:`solver.frames.euler213_to_matrix`), as the paper reports them: the approximation is
   in the *estimation* (the dropped second-order terms, about ε² rad for angles of ε rad),
   not in the matrices. γ and ψ come apart only through sin ω · γ in the X_t rows, so noise
   (and dropped terms) in those rows reach γ and ψ amplified by about 1/sin ω: with the
   paper-like ω of +-5° that is the method's largest noise gain. The paper justifies the linearisation by sin ε ≈ ε (a third-order error), but
   A7 also drops products of two small angles and the 1 - cos ε of the diagonal: those are
   second order.
2. **A11/A12** — for every view of a camera k other than the reference camera,
   C_k^b = (C_t^w C_b^t(main, aux))^T C_k^w; a camera's views are combined by the chordal mean
   (nearest rotation to their sum). The reference camera's C_z^b is A10's.
3. **A.2** — with C_b^w(i) = C_t^w C_b^t(i) (for the Z_t views: C_t^w Rz(Ω), eq. A5):

   * **A16**, over all pairs i < j of Z_t views (zero pose included):
     r_wz(i) - r_wz(j) = (C_b^w(i) - C_b^w(j)) r_bz^b gives z_x, z_y (z_z drops out exactly:
     Rz(Ω_i) - Rz(Ω_j) has a zero third column).
   * gauge ``body_origin_world_z_mm`` (the paper's caliper b_z, our Z_w sign): **A14** over the
     Z_t views, r_wz(i) = r_wb^w + C_b^w(i) r_bz^b with b_z known, gives b_x, b_y and z_z.
     Then **A15** with r_tb^b = (0, 0, h) (CONVENTIONS.md: O_b on the main axis, which A14
     already assumes when it says O_b does not move under Z_t rotations), over all views of
     the reference camera, r_wz(i) - C_b^w(i) r_bz^b = r_wt^w + C_b^w(i) (0, 0, 1)·h, is linear
     in r_wt^w and h: that is what A15 gives, and h follows as the third component of r_tb^b.
     Z_t views all share C_b^w e3 = C_t^w e3, so h and r_wt^w separate only through the X_t
     (or general) views. r_wb^w is A14's (b_x, b_y, b_z), as the paper's Table 3 reports it.
   * gauge ``mount_height_mm`` (h known): **A15** over all views of the reference camera, with
     z_x, z_y from A16, r_wz(i) - C_b^w(i)((0, 0, h) + (z_x, z_y, 0)) = r_wt^w + C_b^w(i) e3 z_z,
     linear in r_wt^w and z_z; r_wb^w = r_wt^w + C_t^w (0, 0, h).
   * **A17/A18**, for every other camera k, over its views:
     r_wk(i) = r_wt^w + C_b^w(i) (r_tb^b + r_bk^b), least squares: the mean of
     C_b^w(i)^T (r_wk(i) - r_wt^w) - r_tb^b.

Each least squares uses the previous steps' estimates as exact, as the paper does; errors
propagate down the chain (the paper's own Section 5, item 2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.dataset import Gauge
from solver.frames import (
    C_b_t,
    Kinematics,
    Mat3,
    Vec3,
    Rz,
    euler213_to_matrix,
    nearest_rotation,
    rvec_tvec_to_pose,
)

PURE_TOL_DEG = 0.01
"""A reading within this of 0° counts as 0 (the 902E-1 is accurate to 8" = 0.0022°)."""

PAPER_ALIGNMENT_BOUND_DEG = 0.5
"""The paper's bound on C_t^w's Euler angles after alignment (Appendix A.1)."""

PAPER_SMALL_ANGLE_CLAIM_DEG = 1.5
"""The paper's own small-angle claim (Appendix A.1: sin ε ≈ ε below 1.5°)."""

UNKNOWNS = ("alpha", "beta", "gamma", "phi", "theta", "psi")
"""Order of A10's unknowns: C_t^w's (α, β, γ), then C_z^b's (φ, θ, ψ)."""

A10Entries = Literal["paper", "all"]


class PaperMethodError(ValueError):
    """The paper's chain cannot run on these views; the message names what is missing."""


@dataclass(frozen=True)
class ZhangView:
    """One view of one camera: Zhang's pose of the camera in the board frame, and the readings.

    ``C_k_w`` is C_k^w (camera to world = board), ``r_wk_w`` the camera origin in the board
    frame (mm); ``main_deg`` (Ω, about Z_t) and ``aux_deg`` (ω, about X_t) the turntable readings.
    """

    frame_id: str
    camera_id: str
    main_deg: float
    aux_deg: float
    C_k_w: np.ndarray
    r_wk_w: np.ndarray

    @classmethod
    def from_rvec_tvec(cls, frame_id: str, camera_id: str, main_deg: float, aux_deg: float,
                       rvec: ArrayLike, tvec_mm: ArrayLike) -> "ZhangView":
        """A view from OpenCV's world-to-camera extrinsics (rvec rad, tvec mm) of calibrateCamera."""
        C_k_w, r_wk_w = rvec_tvec_to_pose(rvec, tvec_mm)
        return cls(frame_id, camera_id, float(main_deg), float(aux_deg), C_k_w, r_wk_w)


@dataclass
class PaperSolution:
    """What the paper's chain gives. Rotations map the first frame to the second (C_k_b = C_k^b);
    vectors in mm: r_wt_w = r_wt^w, r_wb_w the body origin in the world at the zero pose,
    r_bk_b[k] = r_bk^b."""

    C_t_w: np.ndarray
    r_wt_w: np.ndarray
    r_wb_w: np.ndarray
    C_k_b: dict[str, np.ndarray]
    r_bk_b: dict[str, np.ndarray]
    mount_height_mm: float
    """h: given (gauge ``mount_height_mm``) or derived from A15 (gauge ``body_origin_world_z_mm``)."""
    warnings: list[str]
    gauge_used: str = ""
    """Which gauge key was used: ``mount_height_mm`` or ``body_origin_world_z_mm``."""
    diagnostics: dict[str, Any] = field(default_factory=dict)
    """A10's small angles (deg), its rank and residual, and which views each equation used."""


# --- A10 rows ---------------------------------------------------------------------------

def a10_rows_main(main_deg: float, C_z_w: ArrayLike, entries: A10Entries = "paper") -> tuple[NDArray, NDArray, list[str]]:
    """A10's rows for a view of the reference camera rotated about Z_t alone by Ω = ``main_deg``.

    Returns (rows (n, 6) in the unknowns α β γ φ θ ψ [rad], right-hand side (n,), entry labels).
    From A8: C_31 = -α sinΩ + β cosΩ + θ, C_32 = -α cosΩ - β sinΩ - φ,
    C_13 = -θ cosΩ - φ sinΩ - β, C_23 = -θ sinΩ + φ cosΩ + α.
    """
    C = np.asarray(C_z_w, dtype=float)
    a = np.radians(main_deg)
    s, c = np.sin(a), np.cos(a)
    rows = [[-s, c, 0, 0, 1, 0], [-c, -s, 0, -1, 0, 0], [0, -1, 0, -s, -c, 0], [1, 0, 0, c, -s, 0]]
    rhs = [C[2, 0], C[2, 1], C[0, 2], C[1, 2]]
    labels = ["31", "32", "13", "23"]
    if entries == "all":
        # the gamma + psi entries of A8: C_11 - c = s(γ+ψ), C_12 + s = c(γ+ψ), C_21 - s = -c(γ+ψ), C_22 - c = s(γ+ψ)
        rows += [[0, 0, s, 0, 0, s], [0, 0, c, 0, 0, c], [0, 0, -c, 0, 0, -c], [0, 0, s, 0, 0, s]]
        rhs += [C[0, 0] - c, C[0, 1] + s, C[1, 0] - s, C[1, 1] - c]
        labels += ["11", "12", "21", "22"]
    elif entries != "paper":
        raise PaperMethodError(f"a10_entries must be 'paper' or 'all', got {entries!r}")
    return np.array(rows, dtype=float), np.array(rhs, dtype=float), labels


def a10_rows_aux(aux_deg: float, C_z_w: ArrayLike, entries: A10Entries = "paper") -> tuple[NDArray, NDArray, list[str]]:
    """A10's rows for a view of the reference camera rotated about X_t alone by ω = ``aux_deg``.

    From A9 (its [3,2] entry read with ω): C_12 = ψ + γ cosω - β sinω,
    C_13 = -θ - γ sinω - β cosω, C_21 = -γ - θ sinω - ψ cosω, C_31 = β - ψ sinω + θ cosω.
    """
    C = np.asarray(C_z_w, dtype=float)
    a = np.radians(aux_deg)
    s, c = np.sin(a), np.cos(a)
    rows = [[0, -s, c, 0, 0, 1], [0, -c, -s, 0, -1, 0], [0, 0, -1, 0, -s, -c], [0, 1, 0, 0, c, -s]]
    rhs = [C[0, 1], C[0, 2], C[1, 0], C[2, 0]]
    labels = ["12", "13", "21", "31"]
    if entries == "all":
        # the alpha + phi entries of A9: C_22 - c = s(α+φ), C_23 + s = c(α+φ), C_32 - s = -c(α+φ), C_33 - c = s(α+φ)
        rows += [[s, 0, 0, s, 0, 0], [c, 0, 0, c, 0, 0], [-c, 0, 0, -c, 0, 0], [s, 0, 0, s, 0, 0]]
        rhs += [C[1, 1] - c, C[1, 2] + s, C[2, 1] - s, C[2, 2] - c]
        labels += ["22", "23", "32", "33"]
    elif entries != "paper":
        raise PaperMethodError(f"a10_entries must be 'paper' or 'all', got {entries!r}")
    return np.array(rows, dtype=float), np.array(rhs, dtype=float), labels


def a10_system(main_views: Sequence[ZhangView], aux_views: Sequence[ZhangView],
               entries: A10Entries = "paper") -> tuple[NDArray, NDArray]:
    """The stacked A10 system (A, b): rows of every Z_t view, then of every X_t view."""
    blocks = [a10_rows_main(v.main_deg, v.C_k_w, entries)[:2] for v in main_views]
    blocks += [a10_rows_aux(v.aux_deg, v.C_k_w, entries)[:2] for v in aux_views]
    if not blocks:
        return np.zeros((0, 6)), np.zeros(0)
    return np.vstack([b[0] for b in blocks]), np.concatenate([b[1] for b in blocks])


def solve_a10(main_views: Sequence[ZhangView], aux_views: Sequence[ZhangView],
              entries: A10Entries = "paper") -> tuple[Vec3, Vec3, dict[str, Any]]:
    """Least squares of A10: ((α, β, γ) of C_t^w, (φ, θ, ψ) of C_z^b), degrees, and diagnostics.

    Raises PaperMethodError when the views leave a small angle undetermined.
    """
    A, b = a10_system(main_views, aux_views, entries)
    _check_a10_rank(A, main_views, aux_views)
    x, _, rank, sv = np.linalg.lstsq(A, b, rcond=None)
    residual = b - A @ x
    deg = np.degrees(x)
    info = {
        "a10_entries": entries,
        "a10_rows": int(A.shape[0]),
        "a10_rank": int(rank),
        "a10_condition": float(sv[0] / sv[-1]),
        "a10_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(residual ** 2)))),
        "a10_small_angles_deg": dict(zip(UNKNOWNS, (float(v) for v in deg))),
    }
    return deg[:3], deg[3:], info


def _check_a10_rank(A: NDArray, main_views: Sequence[ZhangView], aux_views: Sequence[ZhangView]) -> None:
    omegas = _distinct_angles([v.main_deg for v in main_views])
    if len(omegas) < 2:
        raise PaperMethodError(
            "A10/A16 need views of the reference camera rotated about Z_t alone (aux = 0) at >= 2 "
            f"distinct main readings Ω (the zero pose counts as Ω = 0); got {sorted(omegas) or 'none'}"
        )
    if not aux_views:
        raise PaperMethodError(
            "A10 needs views of the reference camera rotated about X_t alone (main = 0): at least "
            "one at ω ≠ 0 (mod 180°) to separate γ of C_t^w from ψ of C_z^b; got none"
        )
    if A.shape[0] < 6 or np.linalg.matrix_rank(A, tol=1e-9 * max(1.0, np.abs(A).max())) < 6:
        raise PaperMethodError(
            "A10 cannot separate γ (C_t^w) from ψ (C_z^b): the views rotated about X_t alone need one at "
            f"ω ≠ 0 (mod 180°); got ω = {sorted(_distinct_angles([v.aux_deg for v in aux_views]))}"
        )


def _distinct_angles(angles_deg: Sequence[float], decimals: int = 6) -> set[float]:
    """Angles wrapped into [0, 360) and rounded: the distinct readings of one axis."""
    return {round(float(np.mod(a, 360.0)), decimals) % 360.0 for a in angles_deg}


# --- the chain --------------------------------------------------------------------------

def _is_zero(angle_deg: float, tol_deg: float) -> bool:
    return abs(angle_deg) <= tol_deg


def _check_views(views: Sequence[ZhangView]) -> None:
    if not views:
        raise PaperMethodError("no views: the paper's chain needs Zhang's per-view poses of every camera")
    for v in views:
        C = np.asarray(v.C_k_w, dtype=float)
        r = np.asarray(v.r_wk_w, dtype=float)
        if C.shape != (3, 3) or r.shape != (3,):
            raise PaperMethodError(f"view {v.frame_id!r}: C_k_w must be (3, 3) and r_wk_w (3,), got {C.shape} and {r.shape}")
        if not (np.isfinite(C).all() and np.isfinite(r).all() and np.isfinite([v.main_deg, v.aux_deg]).all()):
            raise PaperMethodError(f"view {v.frame_id!r}: pose or readings not finite")


def _check_gauge(gauge: Gauge | None) -> str:
    if gauge is None:
        raise PaperMethodError(
            "no gauge: images fix only r_tb^b + r_bk^b; give mount_height_mm (h) or "
            "body_origin_world_z_mm (the paper's caliper b_z) (CONVENTIONS.md, Gauge)"
        )
    given = [k for k in ("mount_height_mm", "body_origin_world_z_mm") if getattr(gauge, k, None) is not None]
    if len(given) != 1:
        raise PaperMethodError(f"the gauge needs exactly one of mount_height_mm or body_origin_world_z_mm; got {given or 'none'}")
    value = getattr(gauge, given[0])
    if not np.isfinite(value):
        raise PaperMethodError(f"gauge {given[0]} is not finite")
    return given[0]


def _lstsq(A: NDArray, b: NDArray, what: str) -> NDArray:
    x, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    if rank < A.shape[1]:
        raise PaperMethodError(f"{what}: the views leave it undetermined (rank {rank} < {A.shape[1]})")
    return x


def solve_paper(
    views: Sequence[ZhangView],
    gauge: Gauge | None,
    *,
    reference_camera: str = "z",
    kinematics: Kinematics | str = Kinematics.OUTER_AUX_X,
    cameras: Sequence[str] | None = None,
    a10_entries: A10Entries = "paper",
    pure_tol_deg: float = PURE_TOL_DEG,
) -> PaperSolution:
    """The paper's chain (module docstring) on Zhang's per-view poses.

    ``reference_camera`` is camera Z, the one facing the board at the zero pose; ``kinematics``
    gives C_b^t for the general poses (A11/A12/A15/A17/A18); ``cameras``, if given, lists the
    cameras that must all have views; ``a10_entries`` picks A10's rows ("paper" is faithful);
    readings within ``pure_tol_deg`` of 0 count as 0 when sorting views into rotations about Z_t
    alone and X_t alone. Raises :class:`PaperMethodError` naming what is missing.
    """
    _check_views(views)
    gauge_key = _check_gauge(gauge)
    try:
        kin = Kinematics(kinematics)
    except ValueError:
        raise PaperMethodError(f"unknown kinematics {kinematics!r}; know {[k.value for k in Kinematics]}") from None

    by_camera: dict[str, list[ZhangView]] = {}
    for v in views:
        by_camera.setdefault(v.camera_id, []).append(v)
    wanted = list(cameras) if cameras is not None else []
    if reference_camera not in wanted:
        wanted.insert(0, reference_camera)
    missing = [k for k in wanted if not by_camera.get(k)]
    if missing:
        raise PaperMethodError(f"camera(s) {missing} have no views; every camera needs Zhang's poses of its views")

    warnings: list[str] = []
    ref_views = by_camera[reference_camera]
    main_views = [v for v in ref_views if _is_zero(v.aux_deg, pure_tol_deg)]
    aux_views = [v for v in ref_views if _is_zero(v.main_deg, pure_tol_deg)]
    general = [v for v in ref_views if not (_is_zero(v.aux_deg, pure_tol_deg) or _is_zero(v.main_deg, pure_tol_deg))]
    if general:
        warnings.append(
            f"A10 uses only rotations about Z_t alone or X_t alone: {len(general)} view(s) of reference camera "
            f"{reference_camera!r} with both axes turned are left out of A10 (used by A15): "
            + ", ".join(v.frame_id for v in general)
        )

    # 1. A10: C_t^w and C_z^b
    euler_t_w, euler_z_b, diagnostics = solve_a10(main_views, aux_views, a10_entries)
    C_t_w = euler213_to_matrix(euler_t_w)
    C_z_b = euler213_to_matrix(euler_z_b)
    warnings += _small_angle_warnings(euler_t_w, euler_z_b)

    # 2. A11/A12: C_k^b of the other cameras
    C_k_b: dict[str, Mat3] = {reference_camera: C_z_b}
    for k, k_views in by_camera.items():
        if k == reference_camera:
            continue
        total = sum((C_t_w @ C_b_t(v.main_deg, v.aux_deg, kin)).T @ np.asarray(v.C_k_w, dtype=float) for v in k_views)
        C_k_b[k] = nearest_rotation(total)

    # 3. A.2: translations
    e3 = np.array([0.0, 0.0, 1.0])
    C_b_w_main = [C_t_w @ Rz(v.main_deg) for v in main_views]          # A5: C_b'^w = C_t^w Rz(Ω)
    r_main = [np.asarray(v.r_wk_w, dtype=float) for v in main_views]
    C_b_w_ref = [C_t_w @ C_b_t(v.main_deg, v.aux_deg, kin) for v in ref_views]
    r_ref = [np.asarray(v.r_wk_w, dtype=float) for v in ref_views]

    # A16: pairs of Z_t views give z_x, z_y
    rows, rhs = [], []
    for i in range(len(main_views)):
        for j in range(i + 1, len(main_views)):
            rows.append((C_b_w_main[i] - C_b_w_main[j])[:, :2])
            rhs.append(r_main[i] - r_main[j])
    z_xy = _lstsq(np.vstack(rows), np.concatenate(rhs), "A16 (z_x, z_y of r_bz^b)")

    if gauge_key == "body_origin_world_z_mm":
        b_z = float(gauge.body_origin_world_z_mm)
        # A14: r_wz(i) - C_b^w(i) (z_x, z_y, 0) - (0, 0, b_z) = (b_x, b_y, 0) + C_b^w(i) e3 z_z
        A = np.vstack([np.column_stack([np.eye(3)[:, :2], C @ e3]) for C in C_b_w_main])
        b = np.concatenate([r - C @ np.array([z_xy[0], z_xy[1], 0.0]) - np.array([0.0, 0.0, b_z])
                            for C, r in zip(C_b_w_main, r_main)])
        b_x, b_y, z_z = _lstsq(A, b, "A14 (b_x, b_y, z_z)")
        r_bz_b = np.array([z_xy[0], z_xy[1], z_z])
        r_wb_w = np.array([b_x, b_y, b_z])
        # A15 with r_tb^b = (0, 0, h): r_wz(i) - C_b^w(i) r_bz^b = r_wt^w + C_b^w(i) e3 h
        A = np.vstack([np.column_stack([np.eye(3), C @ e3]) for C in C_b_w_ref])
        b = np.concatenate([r - C @ r_bz_b for C, r in zip(C_b_w_ref, r_ref)])
        sol = _lstsq(A, b, "A15 (r_wt^w and h)")
        r_wt_w, h = sol[:3], float(sol[3])
        diagnostics["r_wb_w_from_A15"] = (r_wt_w + C_t_w @ (h * e3)).tolist()
    else:
        h = float(gauge.mount_height_mm)
        # A15 with r_tb^b = (0, 0, h) and z_x, z_y from A16:
        # r_wz(i) - C_b^w(i) ((0, 0, h) + (z_x, z_y, 0)) = r_wt^w + C_b^w(i) e3 z_z
        known = np.array([z_xy[0], z_xy[1], h])
        A = np.vstack([np.column_stack([np.eye(3), C @ e3]) for C in C_b_w_ref])
        b = np.concatenate([r - C @ known for C, r in zip(C_b_w_ref, r_ref)])
        sol = _lstsq(A, b, "A15 (r_wt^w and z_z)")
        r_wt_w = sol[:3]
        r_bz_b = np.array([z_xy[0], z_xy[1], sol[3]])
        r_wb_w = r_wt_w + C_t_w @ (h * e3)

    # A17/A18: r_bk^b of the other cameras
    r_tb_b = h * e3
    r_bk_b: dict[str, Vec3] = {reference_camera: r_bz_b}
    for k, k_views in by_camera.items():
        if k == reference_camera:
            continue
        per_view = [(C_t_w @ C_b_t(v.main_deg, v.aux_deg, kin)).T @ (np.asarray(v.r_wk_w, dtype=float) - r_wt_w) - r_tb_b
                    for v in k_views]
        r_bk_b[k] = np.mean(per_view, axis=0)

    diagnostics["views_used"] = {
        "A10_main": [v.frame_id for v in main_views],
        "A10_aux": [v.frame_id for v in aux_views],
        "A15": [v.frame_id for v in ref_views],
        **{f"A11_A17_{k}": [v.frame_id for v in kv] for k, kv in by_camera.items() if k != reference_camera},
    }
    return PaperSolution(
        C_t_w=C_t_w, r_wt_w=np.asarray(r_wt_w, dtype=float), r_wb_w=np.asarray(r_wb_w, dtype=float),
        C_k_b=C_k_b, r_bk_b=r_bk_b, mount_height_mm=h, warnings=warnings, gauge_used=gauge_key,
        diagnostics=diagnostics,
    )


def _small_angle_warnings(euler_t_w: Vec3, euler_z_b: Vec3) -> list[str]:
    """Say when A10's small angles leave the range the paper claims for its linearisation."""
    out = []
    worst = float(np.max(np.abs(np.concatenate([euler_t_w, euler_z_b]))))
    second_order_deg = float(np.degrees(np.radians(worst) ** 2))
    if np.max(np.abs(euler_t_w)) > PAPER_ALIGNMENT_BOUND_DEG:
        out.append(
            f"C_t^w's Euler angles {np.round(euler_t_w, 4).tolist()} deg exceed the paper's alignment bound of "
            f"{PAPER_ALIGNMENT_BOUND_DEG}°: A10's dropped second-order terms are about {second_order_deg:.3g}° "
            "(more where ω is small); redo the alignment (Appendix A.3) or use method=joint"
        )
    if np.max(np.abs(euler_z_b)) > PAPER_SMALL_ANGLE_CLAIM_DEG:
        out.append(
            f"C_z^b's Euler angles {np.round(euler_z_b, 4).tolist()} deg exceed the paper's small-angle claim of "
            f"{PAPER_SMALL_ANGLE_CLAIM_DEG}°: A10's dropped second-order terms are about {second_order_deg:.3g}°"
        )
    return out
