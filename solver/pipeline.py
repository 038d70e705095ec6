"""Solve a capture folder: detect the board in every frame, then method=joint or method=paper.

The only I/O is reading the capture folder (solver/dataset.py). Frames that cannot be used
(unreadable image, no board, partial board, blur) are rejected with their reason and the
solve goes on with the rest, or refuses and says why.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from solver.calibrate import calibrate_joint, check_frames
from solver.dataset import (
    CameraResult, CameraSigma, Dataset, DatasetError, Intrinsics, Residuals, ResultDocument, TurntableResult,
)
from solver.detection import detect_many
from solver.frames import matrix_to_euler213
from solver.intrinsics import calibrate_intrinsics
from solver.joint import JointSolution
from solver.model import FrameObservation
from solver.paper_method import ZhangView, solve_paper

Progress = Callable[[str], None]


@dataclass
class Detected:
    observations: list[FrameObservation]
    rejected: dict[str, str] = field(default_factory=dict)


def nominal_euler(dataset: Dataset) -> dict[str, np.ndarray]:
    """Nominal installation angles per camera for the Euler branch choice.

    A camera entry may carry ``nominal_euler_213_deg`` (a key this project writes); without it
    the branch nearest (0, 0, 0) is taken, which for the paper's cameras is the nominal one.
    """
    out = {}
    for cam in dataset.manifest.cameras:
        nominal = (cam.model_extra or {}).get("nominal_euler_213_deg")
        out[cam.id] = np.asarray(nominal if nominal is not None else (0.0, 0.0, 0.0), dtype=float)
    return out


def detect_dataset(dataset: Dataset, *, method: str | None = None, workers: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Detected:
    """Board corners of every frame, in the physical board frame; unusable frames with the reason."""
    manifest = dataset.manifest
    load_errors: dict[str, str] = {}

    def loader(frame):  # noqa: ANN001, ANN202
        def load() -> np.ndarray:
            try:
                return dataset.load_image(frame)
            except DatasetError as exc:
                load_errors[frame.id] = str(exc)
                return np.zeros((8, 8), np.uint8)
        return load

    options = {} if method is None else {"method": method}
    detections = detect_many([(f.id, loader(f)) for f in manifest.frames], manifest.board, workers=workers,
                             progress=progress, **options)
    detected = Detected(observations=[])
    for frame in manifest.frames:
        d = detections[frame.id]
        if frame.id in load_errors:
            detected.rejected[frame.id] = load_errors[frame.id]
        elif not d.ok:
            detected.rejected[frame.id] = d.reason or "rejected"
        else:
            reading = None if frame.turntable_deg is None else (frame.turntable_deg.main, frame.turntable_deg.aux)
            detected.observations.append(FrameObservation(frame.id, frame.camera, frame.kind, reading,
                                                          d.object_points, d.image_points))
    return detected


def _image_sizes(dataset: Dataset) -> dict[str, tuple[int, int]]:
    return {c.id: (c.width, c.height) for c in dataset.manifest.cameras}


def solve_joint_dataset(dataset: Dataset, detected: Detected, *, estimate_nonorthogonality: bool = False,
                        progress: Progress | None = None) -> tuple[ResultDocument, JointSolution]:
    m = dataset.manifest
    result, solution = calibrate_joint(
        detected.observations, _image_sizes(dataset), m.gauge, kinematics=m.turntable.kinematics,
        reading_sigma_arcsec=max(m.turntable.accuracy_arcsec, 1e-3),
        estimate_nonorthogonality=estimate_nonorthogonality, nominal_euler=nominal_euler(dataset),
        progress=progress)
    return result, solution


def reference_camera(observations: list[FrameObservation], tol_deg: float = 0.01) -> str:
    """The camera that faces the board at the zero pose: the one with the most pure-axis turntable frames."""
    counts: dict[str, int] = {}
    for f in observations:
        if f.kind == "turntable":
            main, aux = f.reading_deg
            if abs(aux) <= tol_deg or abs(main) <= tol_deg:
                counts[f.camera_id] = counts.get(f.camera_id, 0) + 1
    if not counts:
        raise ValueError("method=paper needs turntable frames turned about one axis at a time (main or aux at 0)")
    return max(counts, key=counts.get)


def solve_paper_dataset(dataset: Dataset, detected: Detected, progress: Progress | None = None) -> ResultDocument:
    """method=paper: Zhang per camera (all its frames), then Appendix A's chain on the turntable views."""
    say = progress or (lambda _m: None)
    m = dataset.manifest
    obs = detected.observations
    camera_ids = [c.id for c in m.cameras]
    check_frames(obs, camera_ids)
    zhang = {}
    for c in camera_ids:
        say(f"Zhang's method for camera {c}")
        zhang[c] = calibrate_intrinsics({f.frame_id: (f.object_points, f.image_points) for f in obs if f.camera_id == c},
                                        _image_sizes(dataset)[c])
    views = [ZhangView.from_rvec_tvec(f.frame_id, f.camera_id, f.reading_deg[0], f.reading_deg[1],
                                      zhang[f.camera_id].rvecs[f.frame_id], zhang[f.camera_id].tvecs[f.frame_id])
             for f in obs if f.kind == "turntable"]
    say("the paper's chain (Appendix A)")
    sol = solve_paper(views, m.gauge, reference_camera=reference_camera(obs), kinematics=m.turntable.kinematics,
                      cameras=camera_ids)
    nominal = nominal_euler(dataset)
    cameras = {}
    for c in camera_ids:
        z = zhang[c]
        s = z.sigma or {}
        intrinsics = z.to_intrinsics()
        intrinsics.rms_px = z.rms_px / np.sqrt(2.0)  # OpenCV's RMS is per point; results are per coordinate
        cameras[c] = CameraResult(
            intrinsics=intrinsics,
            rotation_cam_to_body=tuple(map(tuple, sol.C_k_b[c].tolist())),
            euler_213_deg=tuple(matrix_to_euler213(sol.C_k_b[c], nominal[c]).tolist()),
            position_in_body_mm=tuple(sol.r_bk_b[c].tolist()),
            # Zhang's σ for the intrinsics; the chain gives none for the extrinsics: null, never 0.
            sigma=CameraSigma(fx=s.get("fx"), fy=s.get("fy"), cx=s.get("cx"), cy=s.get("cy"),
                              dist=tuple(s.get(k) for k in ("k1", "k2", "p1", "p2", "k3"))),
        )
    # Residuals per coordinate, as method=joint reports them (OpenCV's are per point).
    per_frame = {name: err / np.sqrt(2.0) for z in zhang.values() for name, err in z.per_view_rms_px.items()}
    rms = float(np.sqrt(np.mean([z.rms_px**2 for z in zhang.values()]) / 2.0))
    warnings = list(sol.warnings) + ["method=paper gives no σ for the extrinsics: their σ are null; the sigma blocks hold only Zhang's intrinsic σ"]
    return ResultDocument(
        method="paper",
        cameras=cameras,
        turntable=TurntableResult(rotation_tt_to_world=tuple(map(tuple, sol.C_t_w.tolist())),
                                  euler_213_deg=tuple(matrix_to_euler213(sol.C_t_w).tolist()),
                                  origin_in_world_mm=tuple(sol.r_wt_w.tolist())),
        body_origin_in_world_mm=tuple(sol.r_wb_w.tolist()),
        gauge=m.gauge,
        residuals=Residuals(rms_px=rms, per_frame=per_frame),
        warnings=warnings,
    )


def solve_dataset(dataset: Dataset, method: str = "joint", *, detector: str | None = None,
                  estimate_nonorthogonality: bool = False, workers: int | None = None,
                  progress: Progress | None = None,
                  detection_progress: Callable[[int, int], None] | None = None) -> ResultDocument:
    """Detect and solve; the result names the dataset by the sha256 of its manifest and lists rejected frames."""
    if method not in ("joint", "paper"):
        raise ValueError(f"unknown method {method!r}; use joint or paper")
    detected = detect_dataset(dataset, method=detector, workers=workers, progress=detection_progress)
    if method == "joint":
        result, solution = solve_joint_dataset(dataset, detected, estimate_nonorthogonality=estimate_nonorthogonality,
                                               progress=progress)
        result._solution = solution  # for the covariance sidecar (solver/uncertainty.py)
    else:
        result = solve_paper_dataset(dataset, detected, progress=progress)
    manifest_sha = hashlib.sha256((dataset.root / "manifest.json").read_bytes()).hexdigest()
    result.dataset = {"sha256": manifest_sha, "frames_used": len(detected.observations)}
    result.rejected_frames = dict(detected.rejected)
    return result
