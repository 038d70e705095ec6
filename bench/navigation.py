"""The paper's navigation experiment (Section 5, Table 5) on the simulated station, against the truth.

Scenario ``paper-navigation``: Table 4's ten beacons, truly at the listed positions plus a
survey error of 0.3963 mm (1σ per axis, one draw per ``--draws`` seed); the body turns about
Z_t through the scenario's headings (36 of 10°) at aux 0; every heading is rendered in all
three cameras, blobs detected (solver/beacons.py) and the pose solved (solver/navigation.py)
from the listed beacons:

* ``prior``: matched from the turntable reading (ψ = main, O_b = 0), as a station would;
* ``search``: no prior at all, minimal-set hypotheses (ambiguous captures are counted);
* ``ideal``: the same listed beacons and correspondences, exact centroids (the true
  beacons' exact projections), the same estimator: what a perfect detector would give.

Prints: coverage (headings with >= 3 beacons, poses, refusals, matching), the Table 5-style
table (mean error and SD per axis over headings) beside the paper's, the ideal-solver
comparison (targets: SD of the difference <= 0.05 mm and <= 0.005° per axis), σ honesty
(RMS of error / reported σ, target 0.7..1.3), and the pose time after detection.

    .venv/bin/python bench/navigation.py [--draws 10] [--workers 2] [--result result.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simulators.render import Renderer  # noqa: E402
from simulators.scene import load_scenario  # noqa: E402
from solver.beacons import BlobSettings, detect_blobs  # noqa: E402
from solver.dataset import load_result  # noqa: E402
from solver.navigation import (  # noqa: E402
    BeaconMap, NavigationRefused, Observations, Pose, Rig, gls_fit, navigate, project_observations, visible_beacons,
)

PAPER_TABLE5 = {  # mean error, SD: attitude (deg) phi, theta, psi; position (mm) x, y, z
    "mean": (-0.0030, -0.0192, 0.0066, -0.0553, 0.0275, -0.0669),
    "sd": (0.1541, 0.1497, 0.1729, 1.6043, 1.6108, 1.8292),
}
AXES = ("φ (deg)", "θ (deg)", "ψ (deg)", "x (mm)", "y (mm)", "z (mm)")


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def run_draw(args: tuple[int, str | None, float]) -> list[dict]:
    """All headings of one beacon error draw: a record per heading."""
    draw, result_path, centroid_sigma = args
    sc = load_scenario("paper-navigation")
    doc = load_result(result_path) if result_path else sc.truth_result()
    rig = Rig.from_result(doc, {c.id: (c.width, c.height) for c in sc.cameras})
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    true = sc.true_beacons_w(draw)
    true_map = BeaconMap(listed.ids, true, listed.sigma_mm)
    renderer = Renderer(sc)
    rng = np.random.default_rng([draw, 99])
    cams = list(rig.cameras.values())
    truth_rig = Rig.from_result(sc.truth_result(), {c.id: (c.width, c.height) for c in sc.cameras})
    records = []
    for psi in sc.navigation.headings_deg:
        truth = Pose.from_euler([0.0, 0.0, psi], [0.0, 0.0, 0.0])
        visible = visible_beacons(truth_rig, true_map, truth, margin_px=BlobSettings().border_px)
        n_true = sum(len(v) for v in visible.values())
        blobs = {}
        for cid in rig.ids:
            img = renderer.render(cid, *sc.navigation_camera_pose(cid, psi), rng, beacons_w=true,
                                  exposure=sc.navigation.exposure)
            blobs[cid] = np.array([b.uv for b in detect_blobs(img)]).reshape(-1, 2)
        rec: dict = {"draw": draw, "psi": psi, "n_true": n_true, "visible": visible,
                     "n_blobs": sum(len(v) for v in blobs.values())}
        prior = Pose.from_euler([0.0, 0.0, psi], [0.0, 0.0, 0.0])
        t0 = time.perf_counter()
        try:
            nav = navigate(blobs, rig, listed, prior=prior, centroid_sigma_px=centroid_sigma, fallback_to_prior=False)
            rec["pose_s"] = time.perf_counter() - t0
            rec["ours"] = _pose_record(nav, psi)
            rec["ids"] = {k: list(v) for k, v in nav.beacons.items()}
            # the ideal solver: exact centroids of the same beacons, same correspondences and estimator
            ci, bi = [], []
            for cid, ids in nav.beacons.items():
                for b in ids:
                    ci.append(rig.ids.index(cid))
                    bi.append(listed.index(b))
            ci, bi = np.array(ci), np.array(bi)
            truth_cams = [truth_rig.cameras[c] for c in rig.ids]
            exact = project_observations(truth_cams, ci, true[bi], truth).uv
            fit = gls_fit(cams, Observations(ci, exact, bi), listed, prior, centroid_sigma,
                          include_calibration=False)
            rec["ideal"] = {"euler": fit.pose.euler_213_deg().tolist(), "pos": fit.pose.r_wb_w.tolist()}
        except NavigationRefused as exc:
            rec["pose_s"] = time.perf_counter() - t0
            rec["refused"] = exc.reason
        t0 = time.perf_counter()
        try:
            blind = navigate(blobs, rig, listed, centroid_sigma_px=centroid_sigma, fallback_to_prior=False)
            rec["search"] = {"ids": {k: list(v) for k, v in blind.beacons.items()}, **_pose_record(blind, psi)}
        except NavigationRefused as exc:
            rec["search"] = {"refused": exc.reason}
        rec["search_s"] = time.perf_counter() - t0
        try:
            up = navigate(blobs, rig, listed, centroid_sigma_px=centroid_sigma, fallback_to_prior=False,
                          max_tilt_deg=10.0)
            rec["upright"] = {"ids": {k: list(v) for k, v in up.beacons.items()}, **_pose_record(up, psi)}
        except NavigationRefused as exc:
            rec["upright"] = {"refused": exc.reason}
        rec["blobs"] = {k: v.tolist() for k, v in blobs.items()}
        records.append(rec)
    return records


def _pose_record(nav, psi: float) -> dict:  # noqa: ANN001
    e = np.asarray(nav.euler_213_deg, float)
    err = np.r_[wrap(e - [0.0, 0.0, psi]), nav.position_mm]
    sig = np.r_[nav.sigma_euler_213_deg, nav.sigma_position_mm]
    return {"euler": e.tolist(), "pos": nav.position_mm.tolist(), "err": err.tolist(), "sigma": sig.tolist(),
            "rms_px": nav.rms_px, "rejected": len(nav.rejected), "missing": len(nav.missing)}


def table5(errs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return errs.mean(axis=0), errs.std(axis=0, ddof=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=10, help="beacon survey-error draws (seeds 1..N)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--result", default=None, help="calibration result.json (default: the scenario's truth)")
    ap.add_argument("--centroid-sigma", type=float, default=0.05)
    a = ap.parse_args()
    t0 = time.perf_counter()
    jobs = [(d, a.result, a.centroid_sigma) for d in range(1, a.draws + 1)]
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as ex:
            per_draw = list(ex.map(run_draw, jobs))
    else:
        per_draw = [run_draw(j) for j in jobs]
    recs = [r for d in per_draw for r in d]
    elapsed = time.perf_counter() - t0
    n_head = len(per_draw[0])
    print(f"paper-navigation: {a.draws} beacon error draws x {n_head} headings, rendered and detected; "
          f"calibration: {a.result or 'the truth'}; {elapsed:.0f} s\n")

    # (a) coverage and matching
    enough = [r for r in recs if r["n_true"] >= 3]
    few = [r for r in recs if r["n_true"] < 3]
    posed = [r for r in enough if "ours" in r]
    correct = [r for r in posed if all(set(r["ids"].get(k, [])) <= set(v) for k, v in r["visible"].items())]
    complete = [r for r in posed if all(set(r["ids"].get(k, [])) == set(v) for k, v in r["visible"].items())]
    refused_few = [r for r in few if r.get("refused") == "too_few"]
    counts = np.bincount([r["n_true"] for r in recs], minlength=6)
    print("(a) coverage, per draw and heading (truth: beacons inside an image)")
    print("    beacons in view:  " + "  ".join(f"{n}: {c}" for n, c in enumerate(counts) if c))
    print(f"    >= 3 beacons: {len(enough)} of {len(recs)} ({len(enough) / a.draws:.1f} of {n_head} headings per draw);"
          f" pose with the turntable prior on {len(posed)}, matching right on {len(correct)} "
          f"(all visible beacons used on {len(complete)})")
    print(f"    < 3 beacons: {len(few)}; refused ('too_few') on {len(refused_few)}; "
          f"a pose anyway on {sum('ours' in r for r in few)}")
    for key, label in (("search", "no prior, any attitude"), ("upright", "no prior, body Z within 10° of vertical")):
        s_ok = [r for r in enough if "euler" in r[key]]
        # right: the correct beacons and the pose the prior-matched solver gets (same data, same estimator)
        s_right = [r for r in s_ok if all(set(r[key]["ids"].get(k, [])) <= set(v) for k, v in r["visible"].items())
                   and "ours" in r and np.all(np.abs(wrap(np.subtract(r[key]["euler"], r["ours"]["euler"]))) < 1e-3)
                   and np.all(np.abs(np.subtract(r[key]["pos"], r["ours"]["pos"])) < 1e-2)]
        s_amb = [r for r in enough if r[key].get("refused") == "ambiguous"]
        by_n = {}
        for r in enough:
            v = by_n.setdefault(r["n_true"], [0, 0, 0])
            v[0] += 1
            v[1] += "euler" in r[key]
            v[2] += r[key].get("refused") == "ambiguous"
        print(f"    search ({label}): pose on {len(s_ok)} of {len(enough)} (right on {len(s_right)}, "
              f"wrong on {len(s_ok) - len(s_right)}), reported ambiguous on {len(s_amb)}; by beacons in view: "
              + ", ".join(f"{n}: {v[1]} posed / {v[2]} ambiguous of {v[0]}" for n, v in sorted(by_n.items())))

    # (d) Table 5
    errs = np.array([r["ours"]["err"] for r in posed])
    mean, sd = table5(errs)
    sds = np.array([table5(np.array([r["ours"]["err"] for r in posed if r["draw"] == d]))[1]
                    for d in range(1, a.draws + 1) if sum(r["draw"] == d for r in posed) > 2])
    print(f"\n(d) Table 5-style: error against the truth over {len(posed)} poses (all draws pooled), "
          "and the spread of the per-draw SD")
    print(f"    {'':8} {'mean':>9} {'SD':>8}   {'SD per draw min..max':>22}   {'paper mean':>10} {'paper SD':>9}")
    for i, ax in enumerate(AXES):
        print(f"    {ax:8} {mean[i]:9.4f} {sd[i]:8.4f}   {sds[:, i].min():10.4f} .. {sds[:, i].max():7.4f}"
              f"   {PAPER_TABLE5['mean'][i]:10.4f} {PAPER_TABLE5['sd'][i]:9.4f}")

    # (b) ideal solver
    diff = np.array([np.r_[wrap(np.subtract(r["ours"]["euler"], r["ideal"]["euler"])),
                           np.subtract(r["ours"]["pos"], r["ideal"]["pos"])] for r in posed])
    dsd = diff.std(axis=0, ddof=1)
    print(f"\n(b) against the ideal solver (exact centroids, same listed beacons), {len(posed)} poses: "
          "SD of the difference per axis")
    print("    " + "   ".join(f"{ax} {v:.5f}" for ax, v in zip(AXES, dsd)))
    ok_b = bool(np.all(dsd[:3] <= 0.005) and np.all(dsd[3:] <= 0.05))
    print(f"    target <= 0.005 deg and <= 0.05 mm: {'met' if ok_b else 'NOT met'}")

    # (c) sigma honesty
    z = np.array([np.divide(r["ours"]["err"], r["ours"]["sigma"]) for r in posed])
    zr = np.sqrt(np.mean(z ** 2, axis=0))
    print(f"\n(c) σ honesty: RMS of error / reported σ per axis over {len(posed)} poses (σ with the survey error)")
    print("    " + "   ".join(f"{ax} {v:.3f}" for ax, v in zip(AXES, zr)))
    print(f"    target 0.7..1.3: {'met' if np.all((zr > 0.7) & (zr < 1.3)) else 'NOT met'}; mean reported σ: "
          + "  ".join(f"{v:.4f}" for v in np.mean([r["ours"]["sigma"] for r in posed], axis=0)))

    # timing: a separate single-process pass over the detected blobs (the sweep above shares the cores)
    sc = load_scenario("paper-navigation")
    doc = load_result(a.result) if a.result else sc.truth_result()
    rig = Rig.from_result(doc, {c.id: (c.width, c.height) for c in sc.cameras})
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    tp = []
    for r in posed:
        blobs = {k: np.asarray(v).reshape(-1, 2) for k, v in r["blobs"].items()}
        prior = Pose.from_euler([0.0, 0.0, r["psi"]], [0.0, 0.0, 0.0])
        runs = []
        for _ in range(7):
            t1 = time.perf_counter()
            navigate(blobs, rig, listed, prior=prior, centroid_sigma_px=a.centroid_sigma, fallback_to_prior=False)
            runs.append(time.perf_counter() - t1)
        tp.append(np.median(runs))
    tp = np.array(tp) * 1e3
    ts = np.array([r["search_s"] for r in enough]) * 1e3
    print(f"\npose after detection, turntable prior (median of 7 runs per capture, one process): median "
          f"{np.median(tp):.2f} ms, 95th percentile {np.percentile(tp, 95):.2f} ms, max {tp.max():.2f} ms "
          f"({len(tp)} captures; target < 5 ms)")
    print(f"search without a prior: median {np.median(ts):.1f} ms, max {ts.max():.1f} ms")
    rej = sum(r["ours"]["rejected"] for r in posed)
    print(f"observations rejected as outliers: {rej}; reprojection RMS median "
          f"{np.median([r['ours']['rms_px'] for r in posed]):.3f} px")


if __name__ == "__main__":
    main()
