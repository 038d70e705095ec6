"""Monte Carlo accuracy of the calibration methods against the simulator's truth.

For each scenario (paper, paper-misaligned, random) and seed: the capture planner's frames,
corners at the truth projection plus Gaussian noise of the scenario's corner σ (0.1 px for
the paper station, the paper's own reprojection level) or, with --render, rendered and
detected images; then method=joint, method=paper and OpenCV's calibrateRobotWorldHandEye
(Shah and Li, per camera, on Zhang's poses). Prints, per parameter, the RMS error against
the truth, and for joint the mean reported σ, the Cramér-Rao σ and the ratios RMS/CRLB and
RMS/σ, beside the paper's Table 3 "Error" column.

    .venv/bin/python bench/solver_accuracy.py [--seeds 20] [--scenarios paper,paper-misaligned,random]

With --render the captures are rendered once into bench/out/render/<optics>/<scenario>-<seed>/
and reused; ``--optics sharp|harsh`` sets every camera's optics (simulators.scene.OPTICS_PRESETS)
and ``--stations N`` is the number of seeds. Then the corners' error against the truth
projection is measured (the corner noise actually there), the Cramér-Rao bound is taken at it,
and the pooled honesty of σ over the extrinsic components (each camera's rotation about the
body axes and position) is printed against the issue's targets:

    .venv/bin/python bench/solver_accuracy.py --render --optics harsh --stations 20 --scenarios random

The targets are judged on the reported σ, after the joint solve's frame-level systematic check
(solver.joint.systematic_check); the lines "all / rotations / positions" print the formal σ
(independent corner errors, before the check) beside it, and the check's line how many cameras it
inflated and by how much.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simulators.capture import simulated_corners, write_capture  # noqa: E402
from simulators.scene import load_scenario  # noqa: E402
from solver.calibrate import calibrate_joint, joint_result  # noqa: E402
from solver.crlb import cramer_rao  # noqa: E402
from solver.dataset import Dataset, load_dataset  # noqa: E402
from solver.frames import matrix_to_euler213, rotation_error_body_deg, rvec_tvec_to_pose  # noqa: E402
from solver.intrinsics import calibrate_intrinsics  # noqa: E402
from solver.model import FrameObservation  # noqa: E402
from solver.camera import PinholeCamera  # noqa: E402
from solver.detection import detect_many  # noqa: E402
from solver.pipeline import Detected, nominal_euler, solve_paper_dataset  # noqa: E402

RENDER_CACHE = Path(__file__).resolve().parent / "out" / "render"
GROSS_PX = 1.0
"""A corner this far from the truth is a mis-detection, counted apart from the corner noise."""
MIXED = {"x": "harsh", "y": "sharp", "z": "sharp"}
"""--optics mixed: camera x's frames from the harsh capture, y's and z's from the sharp one (the
captures of one station and seed share the plan and the truth; only the optics differ)."""

CAMERAS = ("x", "y", "z")
# The paper's Table 3 "Error" column (1σ): Euler angles (deg) and positions (mm).
PAPER_TABLE3 = {
    "C_t_w.euler": (0.0485, 0.0657, 0.0443),
    "x.euler": (0.0413, 0.0990, 0.0153), "y.euler": (0.0301, 0.0920, 0.0157), "z.euler": (0.0485, 0.0657, 0.0443),
    "x.position": (0.2529, 0.4498, 0.4959), "y.position": (0.5358, 0.0825, 0.1963),
    "z.position": (0.3097, 0.3097, 0.2932), "r_wt_w": (0.1496, 0.1496, 0.1496),
}


def synthetic(scenario_name: str, seed: int) -> tuple[Dataset, list[FrameObservation]]:
    """Truth dataset (in memory) and its corners: truth projection plus the scenario's corner noise."""
    manifest, observations = simulated_corners(load_scenario(scenario_name, seed), seed)
    return Dataset(root=Path("."), manifest=manifest), observations


def rendered(scenario_name: str, seed: int, optics: str, detect_options: dict
             ) -> tuple[Dataset, list[FrameObservation]]:
    """The station's capture rendered with ``optics`` (cached in bench/out/render/) and its detected corners."""
    per_camera = MIXED if optics == "mixed" else {}
    sources = {}
    for name in {optics} - {"mixed"} | set(per_camera.values()):
        out = RENDER_CACHE / name / f"{scenario_name}-{seed}"
        for _ in range(360):  # another process renders it: wait for it (bounded, 30 min)
            if (out / "manifest.json").exists() or not any(out.parent.glob(f"{out.name}.tmp*")):
                break
            time.sleep(5)
        if not (out / "manifest.json").exists():
            tmp = out.with_name(out.name + f".tmp{os.getpid()}")
            write_capture(load_scenario(scenario_name, seed).with_optics(name), tmp, seed=seed, workers=1)
            tmp.rename(out)
        sources[name] = load_dataset(out)
    ds = sources[per_camera.get(CAMERAS[0], optics)]

    def image(f):  # noqa: ANN001, ANN202 - the frame from its camera's optics' capture (same plan, same truth)
        src = sources[per_camera.get(f.camera, optics)]
        return src.load_image(next(g for g in src.manifest.frames if g.id == f.id))

    detections = detect_many([(f.id, (lambda f=f: image(f))) for f in ds.manifest.frames],
                             ds.manifest.board, workers=1, **detect_options)
    obs = []
    for f in ds.manifest.frames:
        d = detections[f.id]
        if d.ok:
            reading = None if f.turntable_deg is None else (f.turntable_deg.main, f.turntable_deg.aux)
            obs.append(FrameObservation(f.id, f.camera, f.kind, reading, d.object_points, d.image_points))
    return ds, obs


def corner_errors(ds: Dataset, obs: list[FrameObservation]) -> np.ndarray:
    """Detected minus true corners (N, 2) px over all frames: the truth projection of each corner."""
    truth = ds.truth_result()
    frames = ds.truth_frames()
    sizes = {c.id: (c.width, c.height) for c in ds.manifest.cameras}
    out = []
    for f in obs:
        cam = PinholeCamera.from_intrinsics(truth.cameras[f.camera_id].intrinsics, *sizes[f.camera_id])
        C_k_w, r_wk_w = rvec_tvec_to_pose(frames[f.frame_id].rvec, frames[f.frame_id].tvec_mm)
        uv, _ = cam.project_world(f.object_points, C_k_w, r_wk_w)
        out.append(f.image_points - uv)
    return np.vstack(out)


def opencv_hand_eye(ds: Dataset, obs: list[FrameObservation]) -> dict:
    """cv2.calibrateRobotWorldHandEye per camera: base = turntable, gripper = body, world = board."""
    h = ds.manifest.gauge.mount_height_mm
    out: dict = {"C_k_b": {}, "r_bk_b": {}}
    from solver.frames import C_b_t
    for c in CAMERAS:
        mine = [f for f in obs if f.camera_id == c]
        z = calibrate_intrinsics({f.frame_id: (f.object_points, f.image_points) for f in mine}, (1280, 1024))
        R_w2c, t_w2c, R_b2g, t_b2g = [], [], [], []
        for f in mine:
            if f.kind != "turntable":
                continue
            R_w2c.append(cv2.Rodrigues(z.rvecs[f.frame_id])[0])
            t_w2c.append(z.tvecs[f.frame_id].reshape(3, 1))
            R_b2g.append(C_b_t(*f.reading_deg).T)           # turntable -> body coordinates
            t_b2g.append(np.array([[0.0], [0.0], [-h]]))   # O_t in body coordinates
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(R_w2c, t_w2c, R_b2g, t_b2g)
        out["C_k_b"][c] = R_g2c.T
        out["r_bk_b"][c] = (-R_g2c.T @ t_g2c).ravel()
        if c == "z":  # the camera with the widest rotations gives the turntable
            out["C_t_w"], out["r_wt_w"] = R_b2w, t_b2w.ravel()
    return out


def errors_of(rig: dict, truth, nominal: dict) -> dict[str, np.ndarray]:
    """Per parameter group, the error vector against the truth."""
    e = {}
    for c in CAMERAS:
        C, C_true = rig["C_k_b"][c], np.asarray(truth.cameras[c].rotation_cam_to_body)
        e[f"{c}.rotation_body"] = rotation_error_body_deg(C, C_true)
        true_euler = np.asarray(truth.cameras[c].euler_213_deg)
        e[f"{c}.euler"] = matrix_to_euler213(C, true_euler) - true_euler
        e[f"{c}.position"] = rig["r_bk_b"][c] - np.asarray(truth.cameras[c].position_in_body_mm)
        if "intrinsics" in rig:
            i, t = rig["intrinsics"][c], truth.cameras[c].intrinsics
            e[f"{c}.fx_fy_cx_cy"] = np.array([i.fx - t.fx, i.fy - t.fy, i.cx - t.cx, i.cy - t.cy])
    C_tw_true = np.asarray(truth.turntable.rotation_tt_to_world)
    e["C_t_w.rotation"] = rotation_error_body_deg(rig["C_t_w"], C_tw_true)
    e["C_t_w.euler"] = matrix_to_euler213(rig["C_t_w"]) - np.asarray(truth.turntable.euler_213_deg)
    e["r_wt_w"] = rig["r_wt_w"] - np.asarray(truth.turntable.origin_in_world_mm)
    return e


def rig_of_result(result) -> dict:
    return {
        "C_k_b": {c: np.asarray(result.cameras[c].rotation_cam_to_body) for c in CAMERAS},
        "r_bk_b": {c: np.asarray(result.cameras[c].position_in_body_mm) for c in CAMERAS},
        "C_t_w": np.asarray(result.turntable.rotation_tt_to_world),
        "r_wt_w": np.asarray(result.turntable.origin_in_world_mm),
        "intrinsics": {c: result.cameras[c].intrinsics for c in CAMERAS},
    }


def sigmas_of(result, bound) -> tuple[dict, dict]:
    """Reported σ and the Cramér-Rao σ, per parameter group, same units as the errors."""
    rep, crlb = {}, {}
    for c in CAMERAS:
        s = result.cameras[c].sigma
        rep[f"{c}.rotation_body"] = np.array(s.rotation_body_deg)
        rep[f"{c}.euler"] = np.array(s.euler_213_deg)
        rep[f"{c}.position"] = np.array(s.position_in_body_mm)
        rep[f"{c}.fx_fy_cx_cy"] = np.array([s.fx, s.fy, s.cx, s.cy])
        b = bound.camera_bounds(c)
        crlb[f"{c}.rotation_body"] = b["rotation_body_deg"]
        crlb[f"{c}.position"] = b["position_in_body_mm"]
        crlb[f"{c}.fx_fy_cx_cy"] = b["intrinsics"][:4]
    ts = result.turntable.sigma
    rep["C_t_w.euler"] = np.array(ts.euler_213_deg)
    rep["r_wt_w"] = np.array(ts.origin_in_world_mm)
    t = bound.turntable_bounds()
    crlb["C_t_w.rotation"] = t["rotation_deg"]
    crlb["r_wt_w"] = t["origin_in_world_mm"]
    return rep, crlb


def one_trial(args: tuple[str, int, str | None, dict, bool]) -> dict:
    scenario_name, seed, optics, detect_options, joint_only = args
    ds, obs = rendered(scenario_name, seed, optics, detect_options) if optics else synthetic(scenario_name, seed)
    truth = ds.truth_result()
    nominal = nominal_euler(ds)
    sizes = {c.id: (c.width, c.height) for c in ds.manifest.cameras}
    t0 = time.perf_counter()
    joint, solution = calibrate_joint(obs, sizes, ds.manifest.gauge, nominal_euler=nominal)
    t_joint = time.perf_counter() - t0
    check = getattr(solution, "systematic", None)
    out = {"joint": errors_of(rig_of_result(joint), truth, nominal), "t_joint": t_joint,
           "sigma_px": solution.sigma_px, "systematic_factor": dict(check.factor) if check else {},
           "systematic_ratio": dict(check.ratio) if check else {}}
    if optics:
        e = corner_errors(ds, obs)
        cams = np.concatenate([[f.camera_id] * len(f.image_points) for f in obs])
        gross = np.abs(e).max(axis=1) > GROSS_PX     # mis-detections: the solve's outliers, not noise
        out["gross_corners"] = int(gross.sum())
        e, cams = e[~gross], cams[~gross]
        out["corner_rms_px"] = float(np.sqrt(np.mean(e ** 2)))
        out["corner_bias_px"] = np.mean(e, axis=0)
        out["corner_rms_cam"] = {c: float(np.sqrt(np.mean(e[cams == c] ** 2))) for c in CAMERAS}
        noise = out["corner_rms_px"]
    else:
        noise = load_scenario(scenario_name, seed).corner_noise_px
    bound = cramer_rao(ds, noise, observations=obs)
    out["sigma"], out["crlb"] = sigmas_of(joint, bound)
    if check is not None:   # σ before the systematic check's inflation, for comparison
        formal = dataclasses.replace(solution, covariance=solution.covariance_formal, systematic=None)
        out["sigma_formal"], _ = sigmas_of(joint_result(formal, nominal), bound)
    cam_sigma = getattr(solution, "sigma_px_per_camera", None) or {}
    out["sigma_px_cam"] = {c: cam_sigma.get(c, solution.sigma_px) for c in CAMERAS}
    if joint_only:
        return out
    try:
        out["paper"] = errors_of(rig_of_result(solve_paper_dataset(ds, Detected(obs))), truth, nominal)
    except ValueError as exc:
        out["paper_error"] = str(exc)
    try:
        out["opencv"] = errors_of(opencv_hand_eye(ds, obs), truth, nominal)
    except cv2.error as exc:
        out["opencv_error"] = str(exc)
    return out


def rms(trials: list[dict], method: str, key: str) -> np.ndarray:
    vals = [t[method][key] for t in trials if method in t and key in t[method]]
    return np.sqrt(np.mean(np.square(vals), axis=0)) if vals else np.full(3, np.nan)


def mean_of(trials: list[dict], block: str, key: str) -> np.ndarray:
    vals = [t[block][key] for t in trials if key in t.get(block, {})]
    return np.mean(vals, axis=0) if vals else np.full(3, np.nan)


def fmt(v: np.ndarray, digits: int = 4) -> str:
    return " ".join(f"{x:8.{digits}f}" for x in np.ravel(v))


def report(scenario_name: str, trials: list[dict]) -> None:
    n = len(trials)
    print(f"\n=== {scenario_name}: {n} seeds; RMS error against the truth (deg / mm / px) ===")
    for problem in ("paper_error", "opencv_error"):
        fails = [t[problem] for t in trials if problem in t]
        if fails:
            print(f"  {problem.split('_')[0]} refused on {len(fails)} seeds: {fails[0]}")
    rows = [f"{c}.{g}" for c in CAMERAS for g in ("rotation_body", "euler", "position")] + \
           ["C_t_w.rotation", "C_t_w.euler", "r_wt_w"] + [f"{c}.fx_fy_cx_cy" for c in CAMERAS]
    print(f"{'parameter':18} {'joint RMS':^27} {'joint mean σ':^27} {'CRLB σ':^27} {'RMS/CRLB':^27} "
          f"{'RMS/mean σ':^27} {'paper method RMS':^27} {'OpenCV Shah-Li RMS':^27} {'paper Table 3 σ':^27}")
    worst_crlb, calib = [], []
    for key in rows:
        j = rms(trials, "joint", key)
        s = mean_of(trials, "sigma", key)
        b = mean_of(trials, "crlb", key)
        width = len(j)
        r_b = j / b if not np.isnan(b).all() else np.full(width, np.nan)
        r_s = j / s if not np.isnan(s).all() else np.full(width, np.nan)
        if key.endswith(("rotation_body", "position", "C_t_w.rotation", "r_wt_w")):
            worst_crlb.append((np.nanmax(r_b), key))
            if not np.isnan(r_s).all():
                calib.append((np.nanmin(r_s), np.nanmax(r_s), key))
        p = rms(trials, "paper", key)
        o = rms(trials, "opencv", key)
        t3 = np.array(PAPER_TABLE3.get(key, (np.nan,) * 3))
        cells = [fmt(j), fmt(s), fmt(b), fmt(r_b, 2), fmt(r_s, 2), fmt(p), fmt(o), fmt(t3)]
        if width == 4:
            cells = [" ".join(f"{x:6.3f}" for x in v) for v in (j, s, b)] + [fmt(r_b, 2), fmt(r_s, 2), "", "", ""]
        print(f"{key:18} " + " ".join(f"{c:27}" for c in cells))
    r, k = max(worst_crlb)
    print(f"joint: worst RMS/CRLB over the extrinsic components {r:.2f} ({k}); target <= 1.25")
    lo = min(c[0] for c in calib)
    hi = max(c[1] for c in calib)
    print(f"joint: RMS error / mean reported σ between {lo:.2f} and {hi:.2f} over the extrinsic components; target 0.8..1.25")
    print(f"joint solve time: mean {np.mean([t['t_joint'] for t in trials]):.2f} s")
    pooled(trials)


EXTRINSIC_KEYS = [f"{c}.{g}" for c in CAMERAS for g in ("rotation_body", "position")]


def honesty(trials: list[dict], sigma: str = "sigma",
            keys: list[str] = EXTRINSIC_KEYS) -> tuple[float, float, float, float]:
    """RMS(err/σ), the fractions beyond 2σ and 3σ, and the worst |err/σ| over ``keys`` of every trial."""
    z = np.concatenate([np.ravel(t["joint"][k]) / np.ravel(t[sigma][k]) for t in trials for k in keys])
    return (float(np.sqrt(np.mean(z ** 2))), float(np.mean(np.abs(z) > 2)), float(np.mean(np.abs(z) > 3)),
            float(np.abs(z).max()))


def pooled(trials: list[dict]) -> None:
    """Pooled σ honesty and accuracy over the extrinsic components, against the issue's targets."""
    z = np.concatenate([np.ravel(t["joint"][k]) / np.ravel(t["sigma"][k]) for t in trials for k in EXTRINSIC_KEYS])
    b = np.concatenate([np.ravel(t["joint"][k]) / np.ravel(t["crlb"][k]) for t in trials for k in EXTRINSIC_KEYS])
    n = len(z)
    rms_z, rms_b = float(np.sqrt(np.mean(z ** 2))), float(np.sqrt(np.mean(b ** 2)))
    over2, over3 = float(np.mean(np.abs(z) > 2)), float(np.mean(np.abs(z) > 3))
    sig = np.array([t["sigma_px"] for t in trials])
    print(f"pooled over {len(trials)} stations, {n} extrinsic components (C_k^b about the body axes, r_bk^b):")
    if "corner_rms_px" in trials[0]:
        meas = np.array([t["corner_rms_px"] for t in trials])
        bias = np.array([t["corner_bias_px"] for t in trials])
        print(f"  corner error against the truth: RMS {np.sqrt(np.mean(meas ** 2)):.4f} px per coordinate "
              f"(stations {meas.min():.4f}..{meas.max():.4f}), mean (bias) {np.mean(bias, axis=0).round(4).tolist()} px; "
              f"solve's σ_px {np.sqrt(np.mean(sig ** 2)):.4f}; "
              f"{sum(t['gross_corners'] for t in trials)} corners more than {GROSS_PX:g} px off left out of the RMS")
    else:
        print(f"  solve's σ_px {np.sqrt(np.mean(sig ** 2)):.4f}")
    factors = np.array([max(f) for t in trials for f in t.get("systematic_factor", {}).values()])
    if factors.size:
        ratios = np.array([f for t in trials for f in t["systematic_ratio"].values()])
        print(f"  systematic check (frame-clustered CR2, C_k^b rotation): frame-level ratio median "
              f"{np.median(ratios):.3f} "
              f"(range {ratios.min():.3f}..{ratios.max():.3f}); σ inflated on {int(np.sum(factors > 1.0))} of "
              f"{factors.size} cameras, largest factor each {np.round(np.sort(factors[factors > 1.0]), 2).tolist()}")
    if all("sigma_formal" in t for t in trials):
        for label, keys in (("all", EXTRINSIC_KEYS), ("rotations", [k for k in EXTRINSIC_KEYS if "rotation" in k]),
                            ("positions", [k for k in EXTRINSIC_KEYS if "position" in k])):
            cells = []
            for sigma in ("sigma_formal", "sigma"):
                r, o2, o3, w = honesty(trials, sigma, keys)
                label_s = "formal" if sigma == "sigma_formal" else "reported"
                cells.append(f"{label_s} RMS {r:.3f}, >2σ {100 * o2:.1f} %, "
                             f">3σ {100 * o3:.2f} %, worst {w:.2f}σ")
            print(f"  {label:9}: " + "; ".join(cells))
    if "corner_rms_cam" in trials[0]:
        cells = []
        for c in CAMERAS:
            m = np.sqrt(np.mean([t["corner_rms_cam"][c] ** 2 for t in trials]))
            e = np.sqrt(np.mean([t["sigma_px_cam"][c] ** 2 for t in trials]))
            zc = np.concatenate([np.ravel(t["joint"][k]) / np.ravel(t["sigma"][k]) for t in trials
                                 for k in (f"{c}.rotation_body", f"{c}.position")])
            cells.append(f"{c}: measured {m:.4f}, solve's {e:.4f} px, RMS(err/σ) {np.sqrt(np.mean(zc ** 2)):.2f}")
        print("  per camera: " + "; ".join(cells))
    print(f"  σ honesty RMS(err/σ) {rms_z:.3f}  (target 0.85..1.15: {'met' if 0.85 <= rms_z <= 1.15 else 'NOT met'})")
    print(f"  |err/σ| > 2: {100 * over2:.1f} % (4.6 % expected); > 3: {100 * over3:.2f} % (target <= 1 %: "
          f"{'met' if over3 <= 0.01 else 'NOT met'}); worst {np.abs(z).max():.2f}σ")
    print(f"  accuracy RMS(err/CRLB at the measured corner noise) {rms_b:.3f}  (target <= 1.2: "
          f"{'met' if rms_b <= 1.2 else 'NOT met'})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scenarios", default="paper,paper-misaligned,random")
    ap.add_argument("--stations", type=int, default=None, help="same as --seeds")
    ap.add_argument("--render", action="store_true", help="render and detect images instead of noisy truth corners")
    ap.add_argument("--optics", default="sharp", choices=("sharp", "harsh", "mixed"),
                    help="every camera's optics (--render); mixed: x harsh, y and z sharp")
    ap.add_argument("--joint-only", action="store_true", help="skip method=paper and OpenCV's hand-eye")
    ap.add_argument("--refine", default=None, help="corner refinement passed to detect_board (--render)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--log", default=None, help="append each station's result (pickle) to this file")
    ap.add_argument("--report", default=None, help="only print the pooled figures of a --log file")
    args = ap.parse_args()
    if args.report:
        trials = []
        with open(args.report, "rb") as fh:
            while True:
                try:
                    trials.append(pickle.load(fh))
                except EOFError:
                    break
        pooled(trials)
        return
    seeds = args.stations or args.seeds
    options = {} if args.refine is None else {"refine": args.refine}
    for name in args.scenarios.split(","):
        jobs = [(name, seed, args.optics if args.render else None, options, args.joint_only)
                for seed in range(1, seeds + 1)]
        t0 = time.perf_counter()
        trials = []
        log = Path(args.log) if args.log else None
        with ProcessPoolExecutor(args.workers) as pool:
            for trial in pool.map(one_trial, jobs):
                trials.append(trial)
                if log:  # one line per finished station, so a long run's partial figures survive
                    with log.open("ab") as fh:
                        pickle.dump(trial, fh)
                print(f"station {len(trials)}/{len(jobs)} done ({time.perf_counter() - t0:.0f} s)", flush=True)
        if args.render:
            print(f"\n### rendered, optics {args.optics}, refinement {args.refine or 'default'}")
        report(name, trials)
        print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
