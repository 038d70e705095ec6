"""The camera model: OpenCV's pinhole with distortion (k1, k2, p1, p2, k3 = the paper's kc1..kc5).

Pixels follow OpenCV (centre of the top-left pixel at (0, 0)); points in mm in the camera
frame (x right, y down, z along the optic axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.dataset import Intrinsics
from solver.frames import Mat3, Vec3


UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics A_k, distortion kc_k and the sensor size of one camera."""

    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    width: int
    height: int

    @classmethod
    def from_intrinsics(cls, intrinsics: Intrinsics, width: int, height: int) -> "PinholeCamera":
        return cls(intrinsics.camera_matrix(), intrinsics.dist_coeffs(), width, height)

    def project(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixel coordinates (N, 2) of points (N, 3) mm given in the camera frame."""
        pts = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_world(self, points_w: ArrayLike, C_k_w: Mat3, r_wk_w: Vec3) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Pixels (N, 2) of world points seen by a camera at pose (C_k^w, r_wk^w), and which lie in front."""
        pts_w = np.asarray(points_w, dtype=float).reshape(-1, 3)
        pts_cam = (pts_w - np.asarray(r_wk_w)) @ np.asarray(C_k_w)  # rows: C_w^k (p - r_wk)
        return self.project(pts_cam), pts_cam[:, 2] > 1e-6

    def normalized_rays(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Undistorted normalised coordinates (x/z, y/z) of pixels (N, 2).

        cv2.undistortPoints' default 5 iterations leave up to 1.6e-4 px round-trip error with
        the scenarios' distortion (measured over full 1280 x 1024 pixel grids); these criteria
        bring it to 1e-9 px.
        """
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.dist, criteria=UNDISTORT_CRITERIA).reshape(-1, 2)

    def inside(self, pixels: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Which pixels (N, 2) lie inside the sensor with ``margin_px`` to spare."""
        uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return (
            (uv[:, 0] >= margin_px - 0.5)
            & (uv[:, 0] <= self.width - 0.5 - margin_px)
            & (uv[:, 1] >= margin_px - 0.5)
            & (uv[:, 1] <= self.height - 0.5 - margin_px)
        )
