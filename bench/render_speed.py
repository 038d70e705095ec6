"""Renderer figures: per-camera cache time, per-frame render time, and corner accuracy.

Accuracy is detection minus truth (cv2.projectPoints of the inner corners with the camera's
K and dist), RMS px per coordinate, on a scenario's planned turntable frames for every camera:
findChessboardCorners + cornerSubPix (winSize 5 and 7) and findChessboardCornersSB, at the
scenario's read noise and at none. Run: ``.venv/bin/python bench/render_speed.py
[--scenario paper] [--seed 0] [--frames 11]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from simulators.render import Renderer
from simulators.scene import Scenario, load_scenario
from solver.frames import Mat3, Vec3
from solver.planning import plan_camera

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
DETECTORS = ("subpix-5", "subpix-7", "SB")


def truth_pixels(scenario: Scenario, camera_id: str, C_k_w: Mat3, r_wk_w: Vec3) -> np.ndarray:
    """Truth projection (N, 2) px of the inner corners, row by row."""
    cols, rows = scenario.board.inner_corners
    s = scenario.board.square_mm
    j, i = np.mgrid[0:rows, 0:cols]
    obj = np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=1)
    uv, _ = scenario.camera(camera_id).pinhole.project_world(obj, C_k_w, r_wk_w)
    return uv


def detect(image: np.ndarray, pattern: tuple[int, int], detector: str) -> np.ndarray | None:
    """Corners (N, 2) px found by ``detector``, or None."""
    if detector == "SB":
        found, corners = cv2.findChessboardCornersSB(image, pattern, flags=cv2.CALIB_CB_ACCURACY)
        return corners.reshape(-1, 2) if found else None
    found, corners = cv2.findChessboardCorners(image, pattern,
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    win = int(detector.split("-")[1])
    return cv2.cornerSubPix(image, corners, (win, win), (-1, -1), SUBPIX_CRITERIA).reshape(-1, 2)


def error(detected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Detection minus truth, in the detection's order or its reverse, whichever is nearer."""
    return min((detected - truth, detected[::-1] - truth), key=lambda e: float(np.sum(e ** 2)))


def rms(errors: list[np.ndarray]) -> str:
    if not errors:
        return "   n/a"
    x, y = np.sqrt(np.mean(np.concatenate(errors) ** 2, axis=0))
    return f"{x:.4f} {y:.4f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=11, help="planned turntable frames per camera")
    args = parser.parse_args()
    base = load_scenario(args.scenario, args.seed)
    geometry = base.geometry()
    plans = {c: plan_camera(geometry, c, args.frames).readings_deg for c in base.camera_ids}
    pattern = base.board.inner_corners

    print(f"scenario {base.name}, {sum(map(len, plans.values()))} planned frames, cameras {', '.join(base.camera_ids)}")
    renderer = Renderer(base)
    for camera_id in base.camera_ids:
        t0 = time.perf_counter()
        renderer.rays(camera_id)
        cam = base.camera(camera_id)
        print(f"cache camera {camera_id} ({cam.width} x {cam.height}): {time.perf_counter() - t0:.3f} s")

    camera_id = base.camera_ids[-1]
    main_deg, aux_deg = plans[camera_id][len(plans[camera_id]) // 2]
    C_k_w, r_wk_w = base.camera_pose(camera_id, main_deg, aux_deg)
    times = []
    for n in range(10):
        t0 = time.perf_counter()
        renderer.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(n))
        times.append(time.perf_counter() - t0)
    print(f"render camera {camera_id} at ({main_deg}, {aux_deg}) deg: median {statistics.median(times):.3f} s, "
          f"min {min(times):.3f} s over {len(times)} frames")

    print("\ncorner error, RMS px per coordinate (x y), detection vs truth projection")
    print(f"{'read noise':>12} {'camera':>6} " + " ".join(f"{d:>15}" for d in DETECTORS))
    for noise in (base.render.read_noise_dn, 0.0):
        scenario = base.model_copy(update={"render": base.render.model_copy(update={"read_noise_dn": noise})})
        r = Renderer(scenario)
        total: dict[str, list[np.ndarray]] = {d: [] for d in DETECTORS}
        for camera_id in scenario.camera_ids:
            per_camera: dict[str, list[np.ndarray]] = {d: [] for d in DETECTORS}
            for n, (main_deg, aux_deg) in enumerate(plans[camera_id]):
                C_k_w, r_wk_w = scenario.camera_pose(camera_id, main_deg, aux_deg)
                image = r.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(n))
                truth = truth_pixels(scenario, camera_id, C_k_w, r_wk_w)
                for d in DETECTORS:
                    found = detect(image, pattern, d)
                    if found is None:
                        print(f"  {d}: board not found, camera {camera_id} at ({main_deg}, {aux_deg})")
                        continue
                    per_camera[d].append(error(found, truth))
                    total[d].append(per_camera[d][-1])
            print(f"{noise:>9.1f} DN {camera_id:>6} " + " ".join(f"{rms(per_camera[d]):>15}" for d in DETECTORS))
        print(f"{noise:>9.1f} DN {'all':>6} " + " ".join(f"{rms(total[d]):>15}" for d in DETECTORS))

    camera_id = base.camera_ids[-1]
    print(f"\nthe same, camera {camera_id} only, no read noise, against the blur (sigma px): what is the detector's")
    print(f"{'blur':>12} {'camera':>6} " + " ".join(f"{d:>15}" for d in DETECTORS))
    for blur in (0.0, 0.6, 1.0, 1.5):
        scenario = base.model_copy(update={"render": base.render.model_copy(update={"read_noise_dn": 0.0})})
        r = Renderer(scenario)
        errors: dict[str, list[np.ndarray]] = {d: [] for d in DETECTORS}
        for n, (main_deg, aux_deg) in enumerate(plans[camera_id]):
            C_k_w, r_wk_w = scenario.camera_pose(camera_id, main_deg, aux_deg)
            image = r.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(n), blur_sigma_px=blur)
            truth = truth_pixels(scenario, camera_id, C_k_w, r_wk_w)
            for d in DETECTORS:
                found = detect(image, pattern, d)
                if found is not None:
                    errors[d].append(error(found, truth))
        print(f"{blur:>9.1f} px {camera_id:>6} " + " ".join(f"{rms(errors[d]):>15}" for d in DETECTORS))


if __name__ == "__main__":
    main()
