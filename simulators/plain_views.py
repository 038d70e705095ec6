"""Board views of a plain camera made up with a known truth, for the plain-intrinsics check's tests
and bench (tests/test_intrinsics_clustered.py, bench/cross_validation.py --data synthetic).

The geometry is opencv-left's (OpenCV's sample set): 13 views of a 9 x 6, 25 mm board at 330-480 mm,
tilted up to ±0.6 rad, all corners inside 640 x 480, a camera like its (fx 533, k1 -0.28). Object
points in mm on the board's Z = 0 plane, image points in px (OpenCV pixel convention).
"""

from __future__ import annotations

import cv2
import numpy as np

from solver.board_shape import BoardExtent, warp
from solver.dataset import CheckerboardSpec

K = np.array([[533.0, 0.0, 342.0], [0.0, 533.2, 235.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.28, 0.1, 0.001, -0.0005, 0.0])
TRUTH = {"fx": 533.0, "fy": 533.2, "cx": 342.0, "cy": 235.0}
IMAGE_SIZE = (640, 480)


def synthetic_views(seed: int, noise_px: float = 0.1, n_views: int = 13, sag_mm: float = 0.0) -> dict:
    """``{view id: (object points, image points)}`` with independent Gaussian corner noise of
    ``noise_px`` per coordinate (what the formal σ assumes). ``sag_mm``: each view's board bent by its
    own random sag (solver/board_shape.py's, 1σ ``sag_mm`` at the centre) while the calibration takes
    it flat, an error all corners of a view share and no pose absorbs."""
    rng = np.random.default_rng(seed)
    obj = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0).object_points()
    extent = BoardExtent.of([obj])
    out = {}
    while len(out) < n_views:
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        R = cv2.Rodrigues(rvec)[0]
        t = -R @ np.array([100.0, 62.5, 0]) + np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(330, 480)])
        bent = warp(obj, rng.normal(0.0, sag_mm, 2), extent) if sag_mm else obj
        img = cv2.projectPoints(bent, rvec, t, K, DIST)[0].reshape(-1, 2)
        if img.min() < 5 or img[:, 0].max() > 635 or img[:, 1].max() > 475:
            continue
        out[f"v{len(out)}"] = (obj, img + rng.normal(0, noise_px, img.shape))
    return out
