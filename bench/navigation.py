"""The paper's navigation experiment (Section 5, Table 5) on the simulated station, against the truth.

Scenario ``paper-navigation``: Table 4's ten beacons, truly at the listed positions plus a
survey error of 0.3963 mm (1σ per axis, one draw per ``--draws`` seed); the body turns about
Z_t through the scenario's headings (36 of 10°) at aux 0; every heading is rendered in all
three cameras, blobs detected (solver/beacons.py) and the pose solved (solver/navigation.py)
from the listed beacons:

* priors with an error, as a turntable whose zero is not the beacon frame's would give: for
  each heading error SD of ``--levels`` (default 0.5, 2, 5, 10°) a prior ψ + N(0, SD), O_b +
  N(0, 30 mm) per axis, passed to the solver with that 1σ; counted: wrong poses (target zero
  at every level), headings with >= 3 beacons solved right (target >= 95 % at 5°), refusals
  by reason;
* ``search``: no prior at all, minimal-set hypotheses, any attitude / body Z within 10° / 3°;
* ``ideal``: the same listed beacons and correspondences, exact centroids (the true
  beacons' exact projections), the same estimator: what a perfect detector would give.

Prints: coverage and correspondence per prior level, the Table 5-style table (mean error and
SD per axis over the right poses at 5°) beside the paper's, per level the ideal-solver
comparison (targets: SD of the difference <= 0.05 mm and <= 0.005° per axis) and σ honesty
(RMS of error / reported σ, target 0.7..1.3), and the pose time after detection.

    .venv/bin/python bench/navigation.py [--draws 10] [--workers 2] [--levels 0.5,2,5,10] [--result result.json]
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


PRIOR_LEVELS_DEG = (0.5, 2.0, 5.0, 10.0)
"""Heading error SD of the priors (a turntable whose zero is not the beacon frame's); position SD PRIOR_POSITION_MM."""
PRIOR_POSITION_MM = 30.0
RIGHT_SIGMA = 5.0
"""A pose is right when its beacons are the ones in view and every component is within this many of its reported σ
of the truth (a weak geometry has a σ of 0.7° and 7 mm: a fixed bound would call its right poses wrong)."""


def run_draw(args: tuple[int, str | None, float, tuple[float, ...]]) -> list[dict]:
    """All headings of one beacon error draw: a record per heading (rendered once, solved under every prior level)."""
    draw, result_path, centroid_sigma, levels = args
    sc = load_scenario("paper-navigation")
    doc = load_result(result_path) if result_path else sc.truth_result()
    rig = Rig.from_result(doc, {c.id: (c.width, c.height) for c in sc.cameras})
    listed = BeaconMap.from_arrays(sc.beacons_w, sc.beacon_sigma_mm, [b.id for b in sc.beacons])
    true = sc.true_beacons_w(draw)
    true_map = BeaconMap(listed.ids, true, listed.sigma_mm)
    renderer = Renderer(sc)
    rng = np.random.default_rng([draw, 99])
    prior_rng = np.random.default_rng([draw, 7])
    cams = list(rig.cameras.values())
    truth_rig = Rig.from_result(sc.truth_result(), {c.id: (c.width, c.height) for c in sc.cameras})
    truth_cams = [truth_rig.cameras[c] for c in rig.ids]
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
                     "n_blobs": sum(len(v) for v in blobs.values()), "priors": {}}
        for level in levels:
            prior_err = np.r_[prior_rng.normal(0.0, level), prior_rng.normal(0.0, PRIOR_POSITION_MM, 3)]
            prior = Pose.from_euler([0.0, 0.0, psi + prior_err[0]], prior_err[1:])
            out: dict = {"prior_err": prior_err.tolist()}
            t0 = time.perf_counter()
            try:
                nav = navigate(blobs, rig, listed, prior=prior, prior_sigma_deg=level,
                               prior_sigma_mm=PRIOR_POSITION_MM, centroid_sigma_px=centroid_sigma,
                               fallback_to_prior=False)
                out["pose_s"] = time.perf_counter() - t0
                out.update(_pose_record(nav, psi))
                out["ids"] = {k: list(v) for k, v in nav.beacons.items()}
                out["right"] = _right(out, visible)
                # the ideal solver: exact centroids of the same beacons, same correspondences and estimator
                ci = np.array([rig.ids.index(c) for c, ids in nav.beacons.items() for _ in ids])
                bi = np.array([listed.index(b) for ids in nav.beacons.values() for b in ids])
                exact = project_observations(truth_cams, ci, true[bi], truth).uv
                fit = gls_fit(cams, Observations(ci, exact, bi), listed, nav.pose, centroid_sigma,
                              include_calibration=False)
                out["ideal"] = {"euler": fit.pose.euler_213_deg([0.0, 0.0, psi]).tolist(),
                                "pos": fit.pose.r_wb_w.tolist()}
            except NavigationRefused as exc:
                out["pose_s"] = time.perf_counter() - t0
                out["refused"] = exc.reason
                out["message"] = str(exc)
            rec["priors"][level] = out
        for key, kw in (("search", {}), ("upright", {"max_tilt_deg": 10.0}), ("level3", {"max_tilt_deg": 3.0})):
            t0 = time.perf_counter()
            try:
                nav = navigate(blobs, rig, listed, centroid_sigma_px=centroid_sigma, fallback_to_prior=False, **kw)
                rec[key] = {"ids": {k: list(v) for k, v in nav.beacons.items()}, **_pose_record(nav, psi)}
                rec[key]["right"] = _right(rec[key], visible)
            except NavigationRefused as exc:
                rec[key] = {"refused": exc.reason}
            rec[key + "_s"] = time.perf_counter() - t0
        rec["blobs"] = {k: v.tolist() for k, v in blobs.items()}
        records.append(rec)
    return records


def _right(out: dict, visible: dict[str, list[str]]) -> bool:
    ids_ok = all(set(out["ids"].get(k, [])) <= set(v) for k, v in visible.items())
    err = np.asarray(out["err"])
    return bool(ids_ok and np.all(np.abs(err) <= RIGHT_SIGMA * np.asarray(out["sigma"])))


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
    ap.add_argument("--levels", default=",".join(f"{x:g}" for x in PRIOR_LEVELS_DEG),
                    help="prior heading error SDs, deg, comma-separated")
    a = ap.parse_args()
    levels = tuple(float(x) for x in a.levels.split(","))
    t0 = time.perf_counter()
    jobs = [(d, a.result, a.centroid_sigma, levels) for d in range(1, a.draws + 1)]
    per_draw = []
    with ProcessPoolExecutor(max(a.workers, 1)) as ex:
        for recs_d in ex.map(run_draw, jobs):      # a line per draw as it completes (partial figures if cut short)
            per_draw.append(recs_d)
            enough_d = [r for r in recs_d if r["n_true"] >= 3]
            print(f"draw {recs_d[0]['draw']}: {len(enough_d)} headings with >= 3 beacons; per prior SD "
                  "wrong / right: " + ", ".join(
                      f"{lv:g}° {sum('err' in r['priors'][lv] and not r['priors'][lv]['right'] for r in recs_d)}"
                      f" / {sum(r['priors'][lv].get('right', False) for r in enough_d)}" for lv in levels)
                  + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    recs = [r for d in per_draw for r in d]
    elapsed = time.perf_counter() - t0
    n_head = len(per_draw[0])
    print(f"paper-navigation: {a.draws} beacon error draws x {n_head} headings, rendered and detected; "
          f"calibration: {a.result or 'the truth'}; {elapsed:.0f} s\n")

    # (a) coverage and correspondence under priors with an error
    enough = [r for r in recs if r["n_true"] >= 3]
    few = [r for r in recs if r["n_true"] < 3]
    counts = np.bincount([r["n_true"] for r in recs], minlength=6)
    print("(a) coverage, per draw and heading (truth: beacons inside an image)")
    print("    beacons in view:  " + "  ".join(f"{n}: {c}" for n, c in enumerate(counts) if c))
    print(f"    >= 3 beacons: {len(enough)} of {len(recs)} ({len(enough) / a.draws:.1f} of {n_head} headings per draw)")
    print(f"    priors: heading error ~ N(0, SD), position error ~ N(0, {PRIOR_POSITION_MM:g} mm) per axis, "
          f"passed as the prior's 1σ; right = the beacons in view and within {RIGHT_SIGMA:g}σ (reported) of the truth")
    print(f"    {'prior SD':>9} {'wrong poses':>12} {'right (>=3)':>14} {'refused (>=3)':>24} {'< 3 beacons':>24}")
    for level in levels:
        got = [r["priors"][level] for r in recs]
        wrong = sum("err" in g and not g["right"] for g in got)
        right = sum("err" in r["priors"][level] and r["priors"][level]["right"] for r in enough)
        reasons: dict[str, int] = {}
        for r in enough:
            why = r["priors"][level].get("refused")
            if why:
                reasons[why] = reasons.get(why, 0) + 1
        few_posed = sum("err" in r["priors"][level] for r in few)
        print(f"    {level:8g}° {wrong:12d} {right:6d} ({100 * right / max(len(enough), 1):5.1f} %) "
              f"{', '.join(f'{k} {v}' for k, v in sorted(reasons.items())) or '-':>24} "
              f"{'refused ' + str(len(few) - few_posed) + ', posed ' + str(few_posed):>24}")
    for key, label in (("search", "no prior, any attitude"), ("upright", "no prior, body Z within 10° of vertical"),
                       ("level3", "no prior, body Z within 3° of vertical")):
        s_ok = [r for r in enough if "err" in r[key]]
        s_right = [r for r in s_ok if r[key]["right"]]
        s_amb = [r for r in enough if r[key].get("refused") == "ambiguous"]
        by_n = {}
        for r in enough:
            v = by_n.setdefault(r["n_true"], [0, 0, 0])
            v[0] += 1
            v[1] += "err" in r[key]
            v[2] += r[key].get("refused") == "ambiguous"
        print(f"    search ({label}): pose on {len(s_ok)} of {len(enough)} (right on {len(s_right)}, "
              f"wrong on {len(s_ok) - len(s_right)}), ambiguous on {len(s_amb)}; by beacons in view: "
              + ", ".join(f"{n}: {v[1]} posed / {v[2]} ambiguous of {v[0]}" for n, v in sorted(by_n.items())))

    ref = 5.0 if 5.0 in levels else levels[0]
    posed = [dict(r["priors"][ref], draw=r["draw"]) for r in enough if r["priors"][ref].get("right")]

    # (d) Table 5
    errs = np.array([p["err"] for p in posed])
    mean, sd = table5(errs)
    sds = np.array([table5(np.array([p["err"] for p in posed if p["draw"] == d]))[1]
                    for d in range(1, a.draws + 1) if sum(p["draw"] == d for p in posed) > 2]).reshape(-1, 6)
    print(f"\n(d) Table 5-style, prior SD {ref:g}°: error against the truth over {len(posed)} right poses "
          "(all draws pooled), and the spread of the per-draw SD")
    print(f"    {'':8} {'mean':>9} {'SD':>8}   {'SD per draw min..max':>22}   {'paper mean':>10} {'paper SD':>9}")
    for i, ax in enumerate(AXES):
        lo, hi = (sds[:, i].min(), sds[:, i].max()) if len(sds) else (np.nan, np.nan)
        print(f"    {ax:8} {mean[i]:9.4f} {sd[i]:8.4f}   {lo:10.4f} .. {hi:7.4f}"
              f"   {PAPER_TABLE5['mean'][i]:10.4f} {PAPER_TABLE5['sd'][i]:9.4f}")

    # (b) ideal solver, (c) σ honesty: per prior level
    print("\n(b) against the ideal solver (exact centroids, same listed beacons and correspondences): SD of the "
          "difference per axis; (c) σ honesty: RMS of error / reported σ per axis (target 0.7..1.3)")
    for level in levels:
        pl = [r["priors"][level] for r in enough if r["priors"][level].get("right")]
        if len(pl) < 3:
            print(f"    prior SD {level:g}°: {len(pl)} poses, too few")
            continue
        diff = np.array([np.r_[wrap(np.subtract(p["euler"], p["ideal"]["euler"])),
                               np.subtract(p["pos"], p["ideal"]["pos"])] for p in pl])
        dsd = diff.std(axis=0, ddof=1)
        ok_b = bool(np.all(dsd[:3] <= 0.005) and np.all(dsd[3:] <= 0.05))
        z = np.array([np.divide(p["err"], p["sigma"]) for p in pl])
        zr = np.sqrt(np.mean(z ** 2, axis=0))
        ok_c = bool(np.all((zr > 0.7) & (zr < 1.3)))
        print(f"    prior SD {level:4g}°, {len(pl)} poses: (b) " + " ".join(f"{v:.5f}" for v in dsd)
              + f" [{'met' if ok_b else 'NOT met'}]   (c) " + " ".join(f"{v:.3f}" for v in zr)
              + f" [{'met' if ok_c else 'NOT met'}]")
    print("    axes: " + ", ".join(AXES) + f"; mean reported σ (prior SD {ref:g}°): "
          + "  ".join(f"{v:.4f}" for v in np.mean([p["sigma"] for p in posed], axis=0)))

    # timing: from the sweep (the workers share the cores, so these are upper figures)
    tp = np.array([r["priors"][ref]["pose_s"] for r in enough]) * 1e3
    ts = np.array([r["search_s"] for r in enough]) * 1e3
    print(f"\npose after detection with a prior (SD {ref:g}°), from the sweep: median {np.median(tp):.0f} ms, "
          f"95th percentile {np.percentile(tp, 95):.0f} ms, max {tp.max():.0f} ms ({len(tp)} captures)")
    print(f"search without a prior: median {np.median(ts):.0f} ms, max {ts.max():.0f} ms")
    rej = sum(p["rejected"] for p in posed)
    print(f"observations rejected as outliers (prior SD {ref:g}°): {rej}; reprojection RMS median "
          f"{np.median([p['rms_px'] for p in posed]):.3f} px")


if __name__ == "__main__":
    main()
