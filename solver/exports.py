"""Views of a result document for other tools: OpenCV FileStorage YAML per camera and a Kalibr camchain.

Both are returned as text; the caller decides where they go. R and t are the camera's pose in
the body frame: R = C_k^b (camera to body), t = r_bk^b in mm.
"""

from __future__ import annotations

import cv2
import numpy as np

from solver.dataset import ResultDocument


def opencv_yaml(result: ResultDocument, camera_id: str, width: int, height: int) -> str:
    """One camera as OpenCV FileStorage YAML: camera_matrix, distortion_coefficients, image size, R, t."""
    cam = result.cameras[camera_id]
    fs = cv2.FileStorage(f"{camera_id}.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("camera_id", camera_id)
    fs.write("method", result.method)
    fs.write("image_width", int(width))
    fs.write("image_height", int(height))
    fs.write("camera_matrix", cam.intrinsics.camera_matrix())
    fs.write("distortion_coefficients", cam.intrinsics.dist_coeffs().reshape(-1, 1))
    fs.write("R_cam_to_body", np.asarray(cam.rotation_cam_to_body, dtype=float))
    fs.write("t_cam_in_body_mm", np.asarray(cam.position_in_body_mm, dtype=float).reshape(3, 1))
    if cam.intrinsics.rms_px is not None:
        fs.write("rms_px", float(cam.intrinsics.rms_px))
    return fs.releaseAndGetString()


def _T_cam_body(result: ResultDocument, camera_id: str) -> np.ndarray:
    """4x4 transform from body to camera coordinates (metres, as Kalibr uses)."""
    cam = result.cameras[camera_id]
    C_k_b = np.asarray(cam.rotation_cam_to_body, dtype=float)
    T = np.eye(4)
    T[:3, :3] = C_k_b.T
    T[:3, 3] = -C_k_b.T @ np.asarray(cam.position_in_body_mm, dtype=float) / 1000.0
    return T


def _matrix_yaml(T: np.ndarray, indent: str) -> str:
    return "\n".join(f"{indent}- [{', '.join(f'{v:.12g}' for v in row)}]" for row in T)


def k3_corner_shift_px(fx: float, fy: float, cx: float, cy: float, k3: float, width: int, height: int) -> float:
    """How far (px) dropping the radial term k3 r^6 moves a point at the image's farthest corner: for
    the corner's normalised coordinates (x, y) = ((u - cx)/fx, (v - cy)/fy), r^2 = x^2 + y^2 (taken
    as the undistorted ray, a first-order figure), the shift is |k3| r^6 |(fx x, fy y)|."""
    corners = [(0.0, 0.0), (width - 1.0, 0.0), (0.0, height - 1.0), (width - 1.0, height - 1.0)]
    shifts = []
    for u, v in corners:
        x, y = (u - cx) / fx, (v - cy) / fy
        shifts.append(abs(k3) * (x * x + y * y) ** 3 * np.hypot(fx * x, fy * y))
    return float(max(shifts))


def kalibr_losses(result: ResultDocument, sizes: dict[str, tuple[int, int]]) -> list[str]:
    """What camchain.yaml cannot hold of ``result``, one line per camera: Kalibr's pinhole/radtan
    model has k1, k2, p1, p2 only, so a non-zero k3 is dropped (with the pixel shift it makes at the
    image's farthest corner). Empty when nothing is lost."""
    out = []
    for cid, cam in result.cameras.items():
        intr = cam.intrinsics
        k3 = float(intr.dist[4]) if len(intr.dist) > 4 else 0.0
        if k3 != 0.0:
            w, h = sizes[cid]
            shift = k3_corner_shift_px(intr.fx, intr.fy, intr.cx, intr.cy, k3, w, h)
            out.append(f"camera {cid}: k3 = {k3:.6g} is not in Kalibr's radtan model and is dropped from "
                       f"camchain.yaml (up to {shift:.2f} px at the image corners); use camera-{cid}.yml or "
                       "result.json for the full model")
    return out


def kalibr_camchain(result: ResultDocument, sizes: dict[str, tuple[int, int]]) -> str:
    """A Kalibr-style camchain.yaml: pinhole/radtan intrinsics, T_cam_body, and T_cn_cnm1 between cameras.

    Kalibr's radtan model has k1, k2, p1, p2 only: a non-zero k3 is dropped, and said at the top of
    the file (``kalibr_losses``) and beside the camera.
    """
    lines = [f"# MFNS calibration, method={result.method}; translations in metres; body frame per CONVENTIONS.md"]
    losses = kalibr_losses(result, sizes)
    if losses:
        lines += ["# WARNING: this file does not hold the whole calibration:"] + [f"#   {m}" for m in losses]
    ids = list(result.cameras)
    for n, cid in enumerate(ids):
        intr = result.cameras[cid].intrinsics
        w, h = sizes[cid]
        lines += [
            f"cam{n}:",
            "  camera_model: pinhole",
            f"  intrinsics: [{intr.fx:.10g}, {intr.fy:.10g}, {intr.cx:.10g}, {intr.cy:.10g}]",
            "  distortion_model: radtan",
            f"  distortion_coeffs: [{', '.join(f'{v:.10g}' for v in intr.dist[:4])}]",
            f"  resolution: [{w}, {h}]",
            f"  rostopic: /mfns/{cid}/image_raw",
            "  T_cam_body:",
            _matrix_yaml(_T_cam_body(result, cid), "  "),
        ]
        if abs(intr.dist[4]) > 0:
            lines.append(f"  # k3 = {intr.dist[4]:.6g} is not part of Kalibr's radtan model: dropped (see the top)")
        if n > 0:
            T = _T_cam_body(result, cid) @ np.linalg.inv(_T_cam_body(result, ids[n - 1]))
            lines += ["  T_cn_cnm1:", _matrix_yaml(T, "  ")]
    return "\n".join(lines) + "\n"
