"""Today's capture plan against the information-based plans (solver/info_planner.py), predicted and measured.

For each station (``paper``, ``paper-misaligned`` and ``random`` seeds), planned on the station
file's nominal numbers (intrinsics and installation rounded as SimulatedStation.station_file
states them, never the truth):
- today: solver/planning.py's sweeps ordered for travel, plus 10 hand-held frames per camera;
- info+free: today's hand-held frames kept, the turntable frames chosen to reach today's σ in
  the least motion ("same σ": its motion time against today's);
- info+free@T: today's hand-held frames kept, first today's σ in the least motion, then the rest
  of today's motion time spent towards half today's σ ("same time": σ against today's);
- hands-free: the turntable alone; and hands-free+req: with the hand-held frames it asks for.
Predicted σ is the bound at the truth for the plan's frames (what the estimator can reach);
measured σ is the RMS error over ``--trials`` model-level Monte Carlo trials: corners at the
truth's projection plus 0.1 px noise, readings off by the table's 8 arcsec, and the joint
estimator's fit (solver/joint.py's robust Levenberg-Marquardt on solver/model.py, started 5σ
of the bound away from the truth in every parameter; ``--full-solve``: method=joint from the
corners, Zhang and the closed-form rig first, 3x slower). A single component's measured σ has
a sampling error of about 1/sqrt(2 trials) (9 % at 60 trials, 16 % at 20); the pooled ratio (RMS of the
24 ratios) about 1/sqrt(48 trials). Prints per plan: frames, motion time, measured/predicted
over the 24 extrinsic components (min, median, max, how many within 20 %, pooled) and the
predicted extrinsic σ against today's; then per station and over all the two figures of
"shorter for the same σ".

    .venv/bin/python bench/info_planner.py [--trials 60] [--random 10] [--random-trials 20] [--json OUT]

(29 min on two loaded cores with the defaults.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simulators.scene import Scenario, load_scenario  # noqa: E402
from solver.calibrate import calibrate_joint  # noqa: E402
from solver.camera import PinholeCamera  # noqa: E402
from solver.dataset import Gauge, Intrinsics  # noqa: E402
from solver.frames import euler213_to_matrix, rotation_error_body_deg  # noqa: E402
from solver.info_planner import (  # noqa: E402
    Candidate, MotionProfile, PlannerStation, Targets, _layout, default_targets, frame_information, plan_capture,
    predict, prepare,
)
from solver.initial import ObservabilityError  # noqa: E402
from solver.joint import FIRST_DAMPING, StructuredSolver, levenberg_marquardt  # noqa: E402
from solver.model import FrameObservation  # noqa: E402
from solver.planning import MountedCamera, StationGeometry  # noqa: E402


def stations(scenario: Scenario) -> tuple[PlannerStation, PlannerStation]:
    """(nominal, truth) planner stations; the nominal one as the simulated station's file states it."""
    tt = scenario.turntable
    truth = scenario.geometry()
    nominal_cams = {}
    for c in scenario.cameras:
        f = round(c.fx, -1)
        cam = PinholeCamera.from_intrinsics(Intrinsics(fx=f, fy=f, cx=c.width / 2 - 0.5, cy=c.height / 2 - 0.5),
                                            c.width, c.height)
        nominal_cams[c.id] = MountedCamera(cam, euler213_to_matrix([90.0 * round(a / 90.0) for a in c.euler_213_deg]),
                                           np.array([float(round(v)) for v in c.r_bk_b_mm]))
    nominal = dataclasses.replace(truth, cameras=nominal_cams, C_t_w=np.eye(3),
                                  r_wt_w=np.array([float(round(v, -1)) for v in tt.r_wt_w_mm]))
    motion = MotionProfile(tt.max_speed_deg_s, tt.accel_deg_s2, tt.settle_s)
    obj = scenario.board.spec.object_points()
    make = lambda g: PlannerStation(g, obj, motion, tt.accuracy_arcsec, scenario.corner_noise_px,  # noqa: E731
                                    scenario.capture.margin_px)
    return make(nominal), make(truth)


def truth_bound(truth: PlannerStation, frames: list[Candidate]) -> np.ndarray:
    rig, infos = frame_information(truth, frames)
    return predict(rig, infos, {c: np.zeros((9, 9)) for c in rig.camera_ids}).sigma


def extrinsic_errors(scenario: Scenario, result) -> np.ndarray:  # noqa: ANN001
    """The 24 extrinsic errors in the planner's order (rad for rotations, mm)."""
    out = []
    for c in sorted(scenario.camera_ids):
        cam, t = result.cameras[c], scenario.camera(c)
        out += list(np.radians(rotation_error_body_deg(np.array(cam.rotation_cam_to_body), t.C_k_b)))
        out += list(np.array(cam.position_in_body_mm) - t.r_bk_b)
    tt = result.turntable
    # the model's τ is a left perturbation of C_t^w: C_t_w = exp([τ]x) C_t_w0, so the error is in world axes
    dR = np.array(tt.rotation_tt_to_world) @ scenario.turntable.C_t_w.T
    out += [dR[2, 1], dR[0, 2], dR[1, 0]]
    out += list(np.array(tt.origin_in_world_mm) - scenario.turntable.r_wt_w)
    return np.array(out)


def monte_carlo_full(scenario: Scenario, truth: PlannerStation, frames: list[Candidate], trials: int,
                seed: int) -> tuple[np.ndarray, int]:
    """RMS error of method=joint (from the corners) over ``trials`` simulated captures of ``frames``; and how many solved."""
    layout, x = _layout(truth, frames)
    rng = np.random.default_rng(seed)
    sizes = {c.id: (c.width, c.height) for c in scenario.cameras}
    sq, n = np.zeros(24), 0
    for _ in range(trials):
        xt = x.copy()
        xt[layout.o_readings:layout.o_free] = rng.normal(0.0, truth.reading_sigma_arcsec, layout.o_free - layout.o_readings)
        uv = layout.project(xt) + rng.normal(0.0, truth.corner_noise_px, (layout.n_corners, 2))
        obs, start = [], 0
        for f in layout.frames:
            k = len(f.object_points)
            obs.append(dataclasses.replace(f, image_points=uv[start:start + k]))
            start += k
        try:
            result, _ = calibrate_joint(obs, sizes, Gauge(mount_height_mm=scenario.turntable.mount_height_mm),
                                        kinematics=scenario.turntable.kinematics,
                                        reading_sigma_arcsec=truth.reading_sigma_arcsec)
        except (ObservabilityError, ValueError, np.linalg.LinAlgError):
            continue
        sq += extrinsic_errors(scenario, result) ** 2
        n += 1
    return np.sqrt(sq / max(n, 1)), n


def monte_carlo(scenario: Scenario, truth: PlannerStation, frames: list[Candidate], trials: int,
                seed: int, start_sigmas: float = 5.0) -> tuple[np.ndarray, int]:
    """RMS error of the joint fit over ``trials`` simulated captures of ``frames`` (model level: the
    fit starts ``start_sigmas`` times the bound away from the truth in every parameter, drawn anew
    each trial); and how many converged. The 24 extrinsic errors in the layout's units (rad, mm)."""
    layout, x = _layout(truth, frames)
    rig_size = layout.o_readings
    bound = truth_bound(truth, frames)
    ext = np.array([k * 15 + 9 + j for k in range(len(layout.camera_ids)) for j in range(6)]
                   + list(range(len(layout.camera_ids) * 15, rig_size)))
    spread = np.where(np.isfinite(bound), bound, 0.0) * start_sigmas
    rng = np.random.default_rng(seed)
    blocks = layout.nuisance_blocks()
    structured = lambda M, b: StructuredSolver(M, layout.o_readings, blocks).solve(b)  # noqa: E731
    sigma = truth.corner_noise_px
    fun = lambda p: layout.residuals(p, sigma)  # noqa: E731
    normal = lambda p, w, r: layout.normal_equations(p, sigma, w, r)  # noqa: E731
    sq, n = np.zeros(len(ext)), 0
    for _ in range(trials):
        xt = x.copy()
        xt[layout.o_readings:layout.o_free] = rng.normal(0.0, truth.reading_sigma_arcsec, layout.o_free - layout.o_readings)
        layout.image_points = layout.project(xt) + rng.normal(0.0, sigma, (layout.n_corners, 2))
        x0 = x.copy()
        x0[:rig_size] += rng.normal(0.0, 1.0, rig_size) * spread
        fit = levenberg_marquardt(fun, normal, x0, damping=FIRST_DAMPING, solve=structured)
        if not fit.converged:
            continue
        sq += (fit.x[ext] - xt[ext]) ** 2
        n += 1
    return np.sqrt(sq / max(n, 1)), n


def bench_station(scenario: Scenario, trials: int, seed: int, full_solve: bool = False, label: str = "") -> dict:
    nominal, truth = stations(scenario)
    t0 = time.perf_counter()
    planning = prepare(nominal)
    prep_s = time.perf_counter() - t0
    base = planning.baseline
    targets = default_targets(planning)
    half = Targets(targets.extrinsic * 0.5, {c: v * 0.5 for c, v in targets.projection_px.items()})
    t0 = time.perf_counter()
    plans = {
        "info+free": plan_capture(planning, free_frames=True),
        "info+free@T": plan_capture(planning, free_frames=True, targets=half, time_budget_s=base.motion_s,
                                    floor=targets),
        "hands-free": plan_capture(planning, free_frames=False),
    }
    plan_s = (time.perf_counter() - t0) / len(plans)
    ext = planning.rig.extrinsic_index()
    pos = {(c.camera_id, c.reading_deg): c for c in planning.candidates if c.kind == "turntable"}
    frame_sets = {"today": [pos[(c, (m, a))] for c, m, a in base.readings] + base.free}
    frame_motion = {"today": base.motion_s}
    for name, p in plans.items():
        frame_sets[name] = p.fixed_free + [q.candidate for q in p.poses]
        frame_motion[name] = p.motion_s
    hf = plans["hands-free"]
    if hf.free_requests:
        frame_sets["hands-free+req"] = frame_sets["hands-free"] + [r.candidate for r in hf.free_requests]
        frame_motion["hands-free+req"] = hf.motion_s
    today_pred = today_meas = None
    rows = {}
    for name, frames in frame_sets.items():
        pred = truth_bound(truth, frames)[ext]
        today_pred = pred if name == "today" else today_pred
        t0 = time.perf_counter()
        mc = monte_carlo_full if full_solve else monte_carlo
        meas, solved = mc(scenario, truth, frames, trials, seed) if trials else (np.full(24, np.nan), 0)
        print(f"  {label or scenario.name}: {name}: {len(frames)} frames, {solved}/{trials} trials in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        ratio = meas / pred
        today_meas = meas if name == "today" and solved else today_meas
        rows[name] = {
            "turntable_frames": sum(c.kind == "turntable" for c in frames),
            "free_frames": sum(c.kind == "free" for c in frames),
            "motion_s": round(frame_motion[name], 1),
            "solved": solved,
            "measured_over_predicted": {"min": float(ratio.min()), "median": float(np.median(ratio)),
                                        "max": float(ratio.max()), "pooled": float(np.sqrt(np.mean(ratio**2))),
                                        "within_20pct": int(np.sum(np.abs(ratio - 1) <= 0.2))} if solved else None,
            "predicted_over_today": {"max": float(np.max(pred / today_pred)), "median": float(np.median(pred / today_pred))},
            "measured_over_today_predicted": {"max": float(np.max(meas / today_pred))} if solved else None,
            "measured_over_today_measured": {"max": float(np.max(meas / today_meas)),
                                             "median": float(np.median(meas / today_meas))}
            if solved and today_meas is not None else None,
            "worst_predicted_rotation_deg": float(np.degrees(max(pred[i] for i in range(24) if (i % 6 < 3 and i < 18) or 18 <= i < 21))),
            "worst_predicted_position_mm": float(max(pred[i] for i in range(24) if (i < 18 and i % 6 >= 3) or i >= 21)),
        }
    proj = {"today": base.prediction.projection_px, "hands-free": hf.prediction.projection_px}
    return {"station": label or scenario.name, "plan_prepare_s": round(prep_s, 2), "plan_s": round(plan_s, 2), "plans": rows,
            "projection_px_nominal": proj, "hands_free_met": hf.met, "hands_free_shortfall": hf.shortfall,
            "free_requests": len(hf.free_requests)}


def print_station(doc: dict) -> None:
    print(f"\n== {doc['station']}  (prepare {doc['plan_prepare_s']} s, plan {doc['plan_s']} s each)")
    print(f"{'plan':<15} {'tt':>3} {'free':>4} {'motion s':>8} {'MC n':>4}  {'meas/pred min med max':>22} {'≤20%':>5}"
          f" {'pool':>5}  {'pred/today max med':>18}  {'meas/today max med':>18}  {'rot° max':>8} {'pos mm max':>10}")
    for name, r in doc["plans"].items():
        m, p, q = r["measured_over_predicted"], r["predicted_over_today"], r["measured_over_today_measured"]
        mq = f"{q['max']:>8.2f} {q['median']:>8.2f}" if q else f"{'-':>17}"
        mc = (f"{m['min']:>6.2f} {m['median']:>6.2f} {m['max']:>6.2f}   {m['within_20pct']:>2}/24 {m['pooled']:>5.2f}"
              if m else f"{'(no Monte Carlo)':>37}")
        print(f"{name:<15} {r['turntable_frames']:>3} {r['free_frames']:>4} {r['motion_s']:>8.1f} {r['solved']:>4}  "
              f"{mc}"
              f"  {p['max']:>8.2f} {p['median']:>8.2f}  {mq}  {r['worst_predicted_rotation_deg']:>8.4f} "
              f"{r['worst_predicted_position_mm']:>10.3f}")
    pj = doc["projection_px_nominal"]
    print("projection σ px (nominal, observable area): today " + ", ".join(f"{c} {v:.3f}" for c, v in pj["today"].items())
          + "; hands-free " + ", ".join(f"{c} {v:.3f}" for c, v in pj["hands-free"].items()))
    if not doc["hands_free_met"]:
        print(f"hands-free misses {len(doc['hands_free_shortfall'])} targets, asks for {doc['free_requests']} "
              f"hand-held frames: " + "; ".join(doc["hands_free_shortfall"][:3]) + (" ..." if len(doc["hands_free_shortfall"]) > 3 else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=60, help="Monte Carlo trials on paper and paper-misaligned")
    ap.add_argument("--random", type=int, default=10, help="random stations (seeds 1..N)")
    ap.add_argument("--random-trials", type=int, default=20, help="Monte Carlo trials per random station (0: predicted only)")
    ap.add_argument("--full-solve", action="store_true", help="Monte Carlo through method=joint from the corners")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure as JSON")
    args = ap.parse_args()
    docs = []
    jobs = [(load_scenario("paper"), args.trials, "paper"), (load_scenario("paper-misaligned"), args.trials, "paper-misaligned")]
    jobs += [(load_scenario("random", s), args.random_trials, f"random-{s}") for s in range(1, args.random + 1)]
    t0 = time.perf_counter()
    for n, (scenario, trials, label) in enumerate(jobs):
        doc = bench_station(scenario, trials, seed=100 + n, full_solve=args.full_solve, label=label)
        docs.append(doc)
        print_station(doc)
        sys.stdout.flush()
        if args.json:
            args.json.write_text(json.dumps(docs, indent=1))
    # Summary: time for today's σ, and σ in today's time.
    print("\n== summary over stations")
    for name in ("info+free", "info+free@T", "hands-free", "hands-free+req"):
        pairs = [(d, d["plans"][name]) for d in docs if name in d["plans"]]
        if not pairs:
            continue
        rs = [r for _, r in pairs]
        t_ratio = [r["motion_s"] / d["plans"]["today"]["motion_s"] for d, r in pairs]
        print(f"{name:<15} stations {len(rs):>2}: motion / today's {np.min(t_ratio):.2f}..{np.max(t_ratio):.2f} "
              f"(median {np.median(t_ratio):.2f}); predicted σ / today's, worst component: "
              f"{min(r['predicted_over_today']['max'] for r in rs):.2f}..{max(r['predicted_over_today']['max'] for r in rs):.2f}, "
              f"median component {np.median([r['predicted_over_today']['median'] for r in rs]):.2f}; "
              f"frames {min(r['turntable_frames'] for r in rs)}..{max(r['turntable_frames'] for r in rs)} + "
              f"{min(r['free_frames'] for r in rs)}..{max(r['free_frames'] for r in rs)} hand-held; "
              + (f"measured/predicted median {np.median([r['measured_over_predicted']['median'] for r in mcs]):.2f}, "
                 f"pooled (RMS over components) {np.min([r['measured_over_predicted']['pooled'] for r in mcs]):.2f}.."
                 f"{np.max([r['measured_over_predicted']['pooled'] for r in mcs]):.2f} on {len(mcs)} stations"
                 if (mcs := [r for r in rs if r["measured_over_predicted"]]) else ""))
    print("\n== shorter for the same σ, per station: same σ (info+free): motion / today's; "
          "same time (info+free@T): σ / today's, predicted (and measured) worst and median component")
    for d in docs:
        a, b, today = d["plans"]["info+free"], d["plans"]["info+free@T"], d["plans"]["today"]
        q = b["measured_over_today_measured"]
        print(f"{d['station']:<17} same σ: {a['motion_s']:.1f} s / {today['motion_s']:.1f} s = "
              f"{a['motion_s'] / today['motion_s']:.2f}x (worst σ {a['predicted_over_today']['max']:.2f}x);  "
              f"same time ({b['motion_s']:.1f} s): worst {b['predicted_over_today']['max']:.2f}x, median "
              f"{b['predicted_over_today']['median']:.2f}x"
              + (f" (measured {q['max']:.2f}x, {q['median']:.2f}x)" if q else ""))
    within = [r["measured_over_predicted"]["within_20pct"] for d in docs for r in d["plans"].values()
              if r["measured_over_predicted"]]
    if within:
        print(f"measured within 20 % of predicted: {sum(within)} of {24 * len(within)} components over "
              f"{len(within)} plans")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
