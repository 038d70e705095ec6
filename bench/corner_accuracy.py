"""The detector's corner error against the renderer's truth: bias against noise, and what it depends on.

For the planned frames of a few stations (every camera's turntable and free frames), each frame
is rendered twice, without noise (read and shot noise off: what the detector gets wrong then is
its systematic error, the bias) and with the camera's noise, and detected with each corner
refinement. Printed per refinement: the RMS error per coordinate (all, the noise-free bias, and
the noisy-minus-noise-free part, the noise; corners more than 1 px off in either image are
counted apart as gross errors), the per-frame mean error (a frame-common shift, which
the solve cannot average away within a frame), the correlation of neighbouring corners' errors,
and the bias's RMS binned by the corner's apparent angle (between its two edges in the image)
and scale (corner spacing, px). Pixels in OpenCV's convention.

    .venv/bin/python bench/corner_accuracy.py [--optics sharp] [--stations 2] [--frames 12]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simulators.capture import plan_capture  # noqa: E402
from simulators.render import Renderer  # noqa: E402
from simulators.scene import OPTICS_PRESETS, load_scenario  # noqa: E402
from solver.detection import REFINEMENTS, detect_board  # noqa: E402


GROSS_PX = 1.0
"""A corner this far from the truth (either image) is a gross detection error, counted apart."""


def angle_and_scale(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per corner of a (rows, cols, 2) grid: the apparent angle (deg, 0..90, between the i and j
    directions through it) and the mean spacing to its neighbours (px)."""
    gi = np.gradient(grid, axis=1)
    gj = np.gradient(grid, axis=0)
    cos = np.abs(np.sum(gi * gj, axis=2)) / (np.linalg.norm(gi, axis=2) * np.linalg.norm(gj, axis=2))
    angle = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    scale = 0.5 * (np.linalg.norm(gi, axis=2) + np.linalg.norm(gj, axis=2))
    return angle.ravel(), scale.ravel()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--optics", default="sharp", choices=sorted(OPTICS_PRESETS))
    ap.add_argument("--stations", type=int, default=2)
    ap.add_argument("--frames", type=int, default=12, help="frames per station (spread over its capture)")
    ap.add_argument("--refine", default=",".join(REFINEMENTS))
    args = ap.parse_args()
    refinements = args.refine.split(",")
    rows: dict[str, dict[str, list]] = {r: {"noisy": [], "clean": [], "frame_mean": [], "angle": [], "scale": [],
                                            "nbr": [], "t": []} for r in refinements}
    for seed in range(1, args.stations + 1):
        scenario = load_scenario("random", seed).with_optics(args.optics)
        optics = OPTICS_PRESETS[args.optics]
        quiet = scenario.with_optics(optics.model_copy(update={"electrons_per_dn": None, "read_noise_dn": 0.0}))
        quiet = quiet.model_copy(update={"render": quiet.render.model_copy(update={"read_noise_dn": 0.0})})
        planned = plan_capture(scenario, seed)
        pick = np.linspace(0, len(planned) - 1, args.frames).round().astype(int)
        noisy_r, clean_r = Renderer(scenario), Renderer(quiet)
        board = scenario.board.spec
        for n in pick:
            p = planned[n]
            cam = scenario.camera(p.frame.camera).pinhole
            truth, _ = cam.project_world(board.object_points(), p.C_k_w, p.r_wk_w)
            images = {k: r.render(p.frame.camera, p.C_k_w, p.r_wk_w, np.random.default_rng(1000 * seed + n))
                      for k, r in (("noisy", noisy_r), ("clean", clean_r))}
            for ref in refinements:
                dets = {}
                for k, img in images.items():
                    t0 = time.process_time()
                    dets[k] = detect_board(img, board, refine=ref)
                    rows[ref]["t"].append(time.process_time() - t0)
                if not all(d.ok for d in dets.values()):
                    continue
                e = {k: d.image_points - truth for k, d in dets.items()}
                gross = (np.abs(e["noisy"]) > GROSS_PX).any(axis=1) | (np.abs(e["clean"]) > GROSS_PX).any(axis=1)
                rows[ref]["gross"] = rows[ref].get("gross", 0) + int(gross.sum())
                e = {k: v[~gross] for k, v in e.items()}
                rows[ref]["noisy"].append(e["noisy"])
                rows[ref]["clean"].append(e["clean"])
                rows[ref]["frame_mean"].append(e["noisy"].mean(axis=0))
                grid = truth.reshape(board.rows, board.columns, 2)
                a, s = angle_and_scale(grid)
                rows[ref]["angle"].append(a[~gross])
                rows[ref]["scale"].append(s[~gross])
                g = np.where(gross[:, None], np.nan, d.image_points - truth).reshape(board.rows, board.columns, 2)
                pair = np.stack([g[:, :-1].reshape(-1, 2), g[:, 1:].reshape(-1, 2)])
                rows[ref]["nbr"].append(pair[:, np.isfinite(pair).all(axis=(0, 2))])
    print(f"optics {args.optics}, {args.stations} stations x {args.frames} frames (random-1..{args.stations})")
    for ref in refinements:
        r = rows[ref]
        if not r["noisy"]:
            print(f"{ref}: nothing detected")
            continue
        noisy, clean = np.vstack(r["noisy"]), np.vstack(r["clean"])
        noise = noisy - clean
        fm = np.array(r["frame_mean"])
        nb = np.concatenate(r["nbr"], axis=1)
        corr = np.mean([np.corrcoef(nb[0][:, c], nb[1][:, c])[0, 1] for c in (0, 1)])
        rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
        print(f"\n{ref}: {len(r['noisy'])} frames, {len(noisy)} corners, {1000 * np.median(r['t']):.0f} ms CPU a frame; "
              f"{r.get('gross', 0)} corners more than {GROSS_PX:g} px off (left out below)")
        print(f"  RMS per coordinate: all {rms(noisy):.4f} px, bias (noise-free) {rms(clean):.4f} px, "
              f"noise {rms(noise):.4f} px; mean error {noisy.mean(axis=0).round(4).tolist()} px")
        print(f"  per-frame mean error RMS {rms(fm):.4f} px (independent errors would give {rms(noisy) / np.sqrt(88):.4f}); "
              f"neighbouring corners' error correlation {corr:.2f}")
        angle, scale = np.concatenate(r["angle"]), np.concatenate(r["scale"])
        cb = np.sqrt(np.mean(clean ** 2, axis=1))
        for name, v, edges in (("apparent angle deg", angle, [0, 60, 70, 80, 85, 90.01]),
                               ("corner spacing px", scale, [0, 25, 35, 45, 60, 1e9])):
            cells = []
            for lo, hi in zip(edges[:-1], edges[1:]):
                m = (v >= lo) & (v < hi)
                if m.sum() >= 20:
                    cells.append(f"[{lo:g},{hi:g}) {rms(cb[m]):.4f} (n={m.sum()})")
            print(f"  bias RMS by {name}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
