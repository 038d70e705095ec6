"""From detected corners to a DATASET.md result with method=joint: Zhang per camera, closed-form rig, joint fit.

Input is a list of :class:`solver.model.FrameObservation` (corners already in the physical
board frame) plus the image sizes and the gauge; output is a
:class:`solver.dataset.ResultDocument` with σ. Degrees and mm in the result.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from solver.dataset import (
    CameraResult, CameraSigma, Gauge, Intrinsics, Residuals, ResultDocument, TurntableResult, TurntableSigma,
)
from solver.frames import (
    Kinematics, Mat3, body_origin_in_world, euler213_sigma_deg, matrix_to_euler213, rvec_tvec_to_pose,
)
from solver.intrinsics import IntrinsicsResult, calibrate_intrinsics
from solver.initial import InitialRig, ObservabilityError, PoseView, initial_rig
from solver.joint import JointSolution, solve_joint
from solver.model import FrameObservation, ModelOptions, ParameterLayout, rodrigues

MIN_FRAMES_PER_CAMERA = 4


def check_gauge(gauge: Gauge | None) -> None:
    """Images see only r_tb^b + r_bk^b; splitting it needs exactly one outside number (CONVENTIONS.md)."""
    given = [] if gauge is None else [k for k in ("mount_height_mm", "body_origin_world_z_mm")
                                      if getattr(gauge, k, None) is not None]
    if len(given) != 1:
        raise ObservabilityError(
            "gauge: the images fix only the sum r_tb^b + r_bk^b; give exactly one of mount_height_mm (the "
            "turntable's h) or body_origin_world_z_mm (the caliper value), got "
            + (", ".join(given) if given else "none"))


def check_frames(frames: list[FrameObservation], camera_ids: list[str]) -> None:
    """Structural refusals before any solving: each camera needs frames, turntable ones among them."""
    for c in camera_ids:
        mine = [f for f in frames if f.camera_id == c]
        if len(mine) < MIN_FRAMES_PER_CAMERA:
            raise ObservabilityError(
                f"intrinsics of camera {c!r}: {len(mine)} usable frames, need at least {MIN_FRAMES_PER_CAMERA} "
                "with the board at varied poses (add free frames)")
        if not any(f.kind == "turntable" for f in mine):
            raise ObservabilityError(
                f"C_k_b, r_bk_b of camera {c!r}: no usable turntable frame; take turntable frames at which "
                "it sees the whole board")
    tt = [f.reading_deg for f in frames if f.kind == "turntable"]
    mains = {round(m, 3) for m, _ in tt}
    auxes = {round(a, 3) for _, a in tt}
    if len(mains) < 2 or len(auxes) < 2:
        axis = "main (Z_t)" if len(mains) < 2 else "auxiliary (X_t)"
        raise ObservabilityError(
            f"C_t_w: every turntable frame has the same {axis} reading, so rotations about one axis only; the "
            f"turntable's orientation in the board frame is then confounded with the cameras' installation. "
            f"Add frames turned about the {axis} axis.")


def start_point(frames: list[FrameObservation], cameras: dict[str, IntrinsicsResult], rig: InitialRig,
                layout: ParameterLayout) -> np.ndarray:
    """The joint estimator's start vector from Zhang and the closed-form rig."""
    x = np.zeros(layout.size)
    for k, c in enumerate(layout.camera_ids):
        K, d = cameras[c].K, cameras[c].dist
        o = layout.camera_offset(k)
        x[o:o + 9] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:5]]
        x[o + 12:o + 15] = rig.r_bk_b[c]
    x[layout.o_turntable + 3:layout.o_turntable + 6] = rig.r_wt_w
    for n, i in enumerate(layout.free_frames):
        f = layout.frames[i]
        rvec, tvec = cameras[f.camera_id].rvecs[f.frame_id], cameras[f.camera_id].tvecs[f.frame_id]
        x[layout.o_free + 6 * n:layout.o_free + 6 * n + 6] = np.r_[rvec, tvec]
    return x


def _tuple3(v: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(a) for a in np.asarray(v).ravel())  # type: ignore[return-value]


def _matrix(C: np.ndarray) -> tuple:
    return tuple(_tuple3(row) for row in C)


def _camera_sigma(cov: np.ndarray, o: int, C: np.ndarray, euler: np.ndarray) -> CameraSigma:
    """A camera's σ from the joint covariance ``cov``, its block at offset ``o``."""
    sig = np.sqrt(np.clip(np.diag(cov)[o:o + 15], 0.0, None))
    return CameraSigma(
        fx=sig[0], fy=sig[1], cx=sig[2], cy=sig[3], dist=tuple(sig[4:9]),
        euler_213_deg=_tuple3(euler213_sigma_deg(C, cov[o + 9:o + 12, o + 9:o + 12], euler)),
        rotation_body_deg=_tuple3(np.degrees(sig[9:12])),
        position_in_body_mm=_tuple3(sig[12:15]),
    )


def joint_result(solution: JointSolution, nominal_euler: dict[str, np.ndarray] | None = None) -> ResultDocument:
    """The result document of a joint solution, σ from its covariance.

    When the solve ran its systematic check (solver.joint.systematic_check), each camera also
    carries ``sigma_formal`` (σ from the formal covariance, independent corner errors assumed;
    ``sigma`` is after the check's inflation) and the document ``systematic_check`` (per camera
    the frame-level ratio, the test's degrees of freedom and the factor applied; docs/FORMATS.md).
    """
    lay, x, cov = solution.layout, solution.x, solution.covariance
    sig = solution.sigma()
    check = solution.systematic
    nominal_euler = nominal_euler or {}
    cameras = {}
    for k, c in enumerate(lay.camera_ids):
        o = lay.camera_offset(k)
        v = x[o:o + 9]
        C = lay.C_k_b(x, k)
        nominal = nominal_euler.get(c)
        euler = matrix_to_euler213(C, nominal)
        cam_frames = [f.frame_id for f in lay.frames if f.camera_id == c]
        rms = np.sqrt(np.mean([solution.per_frame_rms_px[f] ** 2 for f in cam_frames]))  # per coordinate
        extra = {}
        if check is not None and solution.covariance_formal is not None:
            extra["sigma_formal"] = _camera_sigma(solution.covariance_formal, o, C, euler)
        cameras[c] = CameraResult(
            intrinsics=Intrinsics(fx=v[0], fy=v[1], cx=v[2], cy=v[3], dist=tuple(v[4:9]), rms_px=float(rms)),
            rotation_cam_to_body=_matrix(C),
            euler_213_deg=_tuple3(euler),
            position_in_body_mm=_tuple3(lay.r_bk_b(x, k)),
            sigma=_camera_sigma(cov, o, C, euler),
            **extra,
        )
    ot = lay.o_turntable
    C_t_w, r_wt_w, h = lay.C_t_w(x), lay.r_wt_w(x), lay.mount_height(x)
    euler_t = matrix_to_euler213(C_t_w)
    per_frame = solution.per_frame_rms_px
    warnings = list(solution.warnings)
    turntable_extra = {}
    if lay.options.estimate_nonorthogonality:
        turntable_extra = {"axis_nonorthogonality_deg": float(x[lay.o_nonorth]),
                           "axis_nonorthogonality_sigma_deg": float(sig[lay.o_nonorth])}
    total = np.sqrt(np.mean(np.square(list(per_frame.values()))))  # per coordinate, as the paper's 0.11 px
    gauge = lay.gauge
    return ResultDocument(
        method="joint",
        cameras=cameras,
        turntable=TurntableResult(
            rotation_tt_to_world=_matrix(C_t_w), euler_213_deg=_tuple3(euler_t), origin_in_world_mm=_tuple3(r_wt_w),
            sigma=TurntableSigma(euler_213_deg=_tuple3(euler213_sigma_deg(C_t_w, cov[ot:ot + 3, ot:ot + 3], euler_t)),
                                 origin_in_world_mm=_tuple3(sig[ot + 3:ot + 6])),
            **turntable_extra,
        ),
        body_origin_in_world_mm=_tuple3(body_origin_in_world(C_t_w, r_wt_w, h)),
        gauge=gauge if gauge.mount_height_mm is not None else Gauge(body_origin_world_z_mm=gauge.body_origin_world_z_mm,
                                                                    derived_mount_height_mm=h),
        residuals=Residuals(rms_px=float(total), per_frame=per_frame, sigma_px=solution.sigma_px,
                            outlier_corners=solution.outliers),
        warnings=warnings,
        **({} if check is None else {"systematic_check": check.to_json()}),
    )


def calibrate_joint(frames: list[FrameObservation], image_sizes: dict[str, tuple[int, int]], gauge: Gauge,
                    kinematics: Kinematics | str = Kinematics.OUTER_AUX_X, reading_sigma_arcsec: float = 8.0,
                    estimate_nonorthogonality: bool = False,
                    nominal_euler: dict[str, np.ndarray] | None = None,
                    progress: Callable[[str], None] | None = None,
                    systematic: bool = True) -> tuple[ResultDocument, JointSolution]:
    """method=joint on detected corners: Zhang per camera, closed-form rig, then the joint fit
    (``systematic``: with its frame-level check of σ, solver.joint.systematic_check)."""
    camera_ids = sorted(image_sizes)
    check_gauge(gauge)
    check_frames(frames, camera_ids)
    say = progress or (lambda _m: None)
    cameras = {}
    for c in camera_ids:
        say(f"Zhang's method for camera {c}")
        cameras[c] = calibrate_intrinsics(
            {f.frame_id: (f.object_points, f.image_points) for f in frames if f.camera_id == c}, image_sizes[c])
    views = []
    for f in frames:
        if f.kind == "turntable":
            C_k_w, r_wk_w = rvec_tvec_to_pose(cameras[f.camera_id].rvecs[f.frame_id], cameras[f.camera_id].tvecs[f.frame_id])
            views.append(PoseView(f.frame_id, f.camera_id, f.reading_deg[0], f.reading_deg[1], C_k_w, r_wk_w))
    rig = initial_rig(views, gauge, camera_ids, kinematics)
    options = ModelOptions(kinematics=Kinematics(kinematics), reading_sigma_arcsec=reading_sigma_arcsec,
                           estimate_nonorthogonality=estimate_nonorthogonality)
    layout = ParameterLayout(camera_ids=camera_ids, frames=frames, gauge=gauge, options=options,
                             C_k_b0=rig.C_k_b, C_t_w0=rig.C_t_w)
    x0 = start_point(frames, cameras, rig, layout)
    sigma0 = max(min(c.rms_px for c in cameras.values()) / np.sqrt(2.0), 0.01)
    solution = solve_joint(layout, x0, sigma0, progress=say, systematic=systematic)
    return joint_result(solution, nominal_euler), solution


__all__ = ["calibrate_joint", "check_frames", "joint_result"]
