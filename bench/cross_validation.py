"""Is σ honest on real images? Seeded split-half and leave-one-image-out cross-validation of Zhang's method.

Data (../shared/data, see its README): OpenCV's left camera set (13 images, 9x6 corners) split
into halves of 6 and 7 images, each calibrated as ``mfns intrinsics`` does (default detector and
flags); Zhang's own 1998 data (5 images, measured corners), whose 5 views cannot be split into
calibratable halves, split instead by squares (each of the 64 squares' four corners go to one
half, every view keeps about half its squares: errors shared within a view cancel, so this split
checks the corner noise, not view-level errors). Per split:

* per intrinsic fx, fy, cx, cy: z = Δ / √(σa² + σb²), Δ the difference of the halves' estimates;
  printed is RMS(z) over the splits (1 if σ is honest; target 0.8-1.3);
* the projection difference of the two halves over the image grid, after the best rotation
  between their camera frames (mrcal's cross-validation: the halves' camera frames need not
  coincide), against √(σa² + σb²) of their projection uncertainties (solver/uncertainty.py,
  mean-frames reference), RMS over the grid cells inside both halves' observed area.

Then leave-one-image-out on all images (the check of view-level errors zhang1998 allows): z =
(θ_(i) - θ)/√(σ_(i)² - σ²), see :func:`leave_one_image_out`. With ``--sigma inflated`` each of
θ_(i) and θ carries its own data-dependent inflation, so σ_(i)² - σ² is no longer the information
image i added (pairs where it is not positive are left out and counted): a consistency check, not
an independent one. The split halves at seeds 10-49 are independent of the check's one constant
(solver.intrinsics.CLUSTER_TEST_LEVEL, chosen on seeds 0-9 and 50-99).

``--data synthetic``: known truth and independent corner noise (simulators.plain_views.synthetic_views, opencv-left's
geometry made up), where the formal σ is right by construction and the check should stay quiet:
RMS((θ - truth)/σ) of the 13-view calibrations and of their 6/7 halves, and how often σ was
inflated (seeds 0-99 chose the constant: report from 100). ``--sag-mm 0.5`` bends each view's
board its own way (errors shared within a view, calibrated flat): there the check must inflate.

``--sigma`` chooses how each calibration's σ is made: ``plain`` (the residuals' σ), ``inflated``
(``systematic_check=True``, the ``mfns intrinsics`` default), ``sag`` (the board's sag estimated),
``weights`` (per-view corner σ), or a mix such as ``sag+inflated``.

    .venv/bin/python bench/cross_validation.py [--splits 10] [--first-seed 10] [--sigma inflated] [--data opencv-left,zhang1998]
    .venv/bin/python bench/cross_validation.py --data synthetic --splits 100 --first-seed 100 [--sag-mm 0.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from solver.dataset import CheckerboardSpec  # noqa: E402
from solver.detection import detect_many  # noqa: E402
from solver.intrinsics import calibrate_intrinsics, intrinsics_covariance  # noqa: E402
from solver.model import distort_project  # noqa: E402
from solver.uncertainty import mean_frames_projection_uncertainty, rays  # noqa: E402
from simulators.plain_views import K as SYNTHETIC_K, synthetic_views  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KEYS = ("fx", "fy", "cx", "cy")


def opencv_left() -> tuple[dict, tuple[int, int], str]:
    spec = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0)
    paths = sorted((DATA / "opencv-left").glob("left*.jpg"))
    dets = detect_many([(p.stem, (lambda p=p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))) for p in paths], spec)
    return {n: (d.object_points, d.image_points) for n, d in dets.items() if d.ok}, (640, 480), "views"


def zhang1998() -> tuple[dict, tuple[int, int], str]:
    folder = DATA / "zhang1998" / "points"
    model = np.loadtxt(folder / "Model.txt").reshape(-1, 2) * 25.4          # inches -> mm
    obj = np.column_stack([model, np.zeros(len(model))])
    return {f"data{k}": (obj, np.loadtxt(folder / f"data{k}.txt").reshape(-1, 2)) for k in range(1, 6)}, (640, 480), "squares"


def split(views: dict, how: str, rng: np.random.Generator) -> tuple[dict, dict]:
    names = list(views)
    if how == "views":
        order = rng.permutation(len(names))
        h = len(names) // 2
        return ({names[i]: views[names[i]] for i in order[:h]}, {names[i]: views[names[i]] for i in order[h:]})
    n_squares = len(next(iter(views.values()))[0]) // 4
    side = rng.permutation(n_squares) % 2 == 0
    a, b = {}, {}
    for n, (obj, img) in views.items():
        mask = np.repeat(side, 4)
        a[n], b[n] = (obj[mask], img[mask]), (obj[~mask], img[~mask])
    return a, b


def calibrate(views: dict, size: tuple[int, int], how_sigma: str):
    """A half's intrinsics, the 9x9 covariance of its intrinsics, and its projection uncertainty at
    the boards' median depth (mean-frames reference)."""
    r = calibrate_intrinsics(views, size, **kwargs_of(how_sigma))
    cov, names = intrinsics_covariance(r, views)
    d = float(np.median([r.tvecs[n][2] for n in names]))
    pu = mean_frames_projection_uncertainty(np.r_[r.fx, r.fy, r.cx, r.cy, r.dist], [r.rvecs[n] for n in names],
                                            [r.tvecs[n] for n in names], cov, size[0], size[1], d,
                                            [views[n][1] for n in names])
    return r, cov[:9, :9], pu


def _intr(r) -> np.ndarray:  # noqa: ANN001
    return np.r_[r.fx, r.fy, r.cx, r.cy, r.dist]


def rotation_fitted_difference(ia: np.ndarray, ib: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 2) px: each pixel's ray under intrinsics a, turned by the best rotation between the two
    camera frames (Kabsch over the pixels), projected under intrinsics b, minus the pixel. Rays at
    infinity: the halves' camera frames may differ by a rotation and a translation, and only the
    rotation is seen there (mrcal compares two calibrations this way)."""
    va = np.column_stack([rays(ia, q), np.ones(len(q))])
    vb = np.column_stack([rays(ib, q), np.ones(len(q))])
    va /= np.linalg.norm(va, axis=1, keepdims=True)
    vb /= np.linalg.norm(vb, axis=1, keepdims=True)
    U, _, Wt = np.linalg.svd(vb.T @ va)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Wt)]) @ Wt
    return distort_project(va @ R.T, np.broadcast_to(ib, (len(q), 9))) - q


def projection_ratio(ra, ca, pa, rb, cb, pb) -> tuple[float, float, float]:  # noqa: ANN001
    """Over the grid cells inside both halves' observed area: RMS |Δq| of the rotation-fitted
    difference, RMS of its predicted 1σ (linear propagation of both halves' intrinsics covariance,
    which already carries the board poses' correlations), and RMS of the Mahalanobis ratio
    √(Δqᵀ C⁻¹ Δq / 2) (1 when the covariance is honest)."""
    gx, gy = np.meshgrid(pa.grid_x_px, pa.grid_y_px)
    inside = (pa.observed & pb.observed).ravel()
    q = np.column_stack([gx.ravel(), gy.ravel()])[inside]
    ia, ib = _intr(ra), _intr(rb)
    d0 = rotation_fitted_difference(ia, ib, q)
    steps = np.r_[1e-3 * np.ones(4), 1e-6 * np.ones(5)]
    Ja = np.stack([(rotation_fitted_difference(ia + e, ib, q) - rotation_fitted_difference(ia - e, ib, q)) / (2 * h)
                   for e, h in ((np.eye(9)[p] * steps[p], steps[p]) for p in range(9))], axis=2)
    Jb = np.stack([(rotation_fitted_difference(ia, ib + e, q) - rotation_fitted_difference(ia, ib - e, q)) / (2 * h)
                   for e, h in ((np.eye(9)[p] * steps[p], steps[p]) for p in range(9))], axis=2)
    C = np.einsum("nip,pq,njq->nij", Ja, ca, Ja) + np.einsum("nip,pq,njq->nij", Jb, cb, Jb)
    C += np.eye(2) * 1e-12
    m2 = np.einsum("ni,nij,nj->n", d0, np.linalg.inv(C), d0)
    return (float(np.sqrt(np.mean(np.sum(d0**2, axis=1)))), float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))),
            float(np.sqrt(np.mean(m2) / 2.0)))


TARGET = (0.8, 1.3)


def _verdict(values: list[float]) -> str:
    ok = all(TARGET[0] <= v <= TARGET[1] for v in values)
    return f"target {TARGET[0]}-{TARGET[1]}: {'met' if ok else 'NOT met'}"


def kwargs_of(how_sigma: str) -> dict:
    return {"systematic_check": "inflated" in how_sigma, "board_sag": "sag" in how_sigma,
            "per_view_noise": "weights" in how_sigma}


def split_halves(name: str, views: dict, size: tuple[int, int], how: str, seeds: range, how_sigma: str) -> None:
    z = {k: [] for k in KEYS}
    proj = []
    for seed in seeds:
        a, b = split(views, how, np.random.default_rng(seed))
        (ra, ca, pa), (rb, cb, pb) = calibrate(a, size, how_sigma), calibrate(b, size, how_sigma)
        for k in KEYS:
            sa, sb = ra.sigma[k], rb.sigma[k]
            z[k].append((getattr(ra, k) - getattr(rb, k)) / np.hypot(sa, sb))
        proj.append(projection_ratio(ra, ca, pa, rb, cb, pb))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in z.items()}
    pooled = float(np.sqrt(np.mean(np.square([v for vs in z.values() for v in vs]))))
    p = np.array(proj)
    ratio = float(np.sqrt(np.mean(p[:, 2] ** 2)))
    print(f"{name:12} {how} split halves, seeds {seeds.start}-{seeds.stop - 1}, σ {how_sigma}: RMS Δ/√(σa²+σb²) "
          + "  ".join(f"{k} {v:.2f}" for k, v in rms.items()) + f"  pooled {pooled:.2f}; {_verdict(list(rms.values()))}")
    print(f"{'':12} projection in the observed area: RMS |Δq| {np.sqrt(np.mean(p[:, 0] ** 2)):.4f} px, "
          f"its predicted RMS 1σ {np.sqrt(np.mean(p[:, 1] ** 2)):.4f} px, RMS Mahalanobis ratio "
          f"{ratio:.2f}; {_verdict([ratio])}")


def corner_sigma(r, views: dict) -> float:  # noqa: ANN001
    """The corner 1σ per coordinate a calibration's formal σ is scaled by: √(Σ r² / (2N - P)), px."""
    n = sum(len(np.asarray(views[k][1]).reshape(-1, 2)) for k in r.rvecs)
    p = sum(v is not None for v in r.sigma.values()) + 6 * len(r.rvecs)
    return r.rms_px * np.sqrt(n / (2 * n - p))


def leave_one_image_out(name: str, views: dict, size: tuple[int, int], how_sigma: str) -> None:
    """Each image left out in turn: z = (θ_(i) - θ) / √(σ_(i)² - σ²), θ from all images and θ_(i)
    without image i, each with its own σ model, σ_(i) rescaled to the full set's corner σ (a
    left-out noisy image lowers the residuals' σ, which is not information). Nested estimates:
    σ_(i)² - σ² is the variance of their difference when σ is honest (Hausman), so RMS z over the
    images is 1; it asks whether what one image moves the intrinsics by matches what σ says that
    image contributes.

    With the systematic check each σ is inflated by its own data's factors, and with few views a
    subset's test (fewer degrees of freedom) fires where the full set's did not or the reverse, so
    σ_(i)² - σ² mixes two variance models. Printed beside it: the same z with both σ formal and
    their difference scaled by the full set's factors (``sigma_scales``: one variance model for the
    data, estimated on all of it), i.e. z = (θ_(i) - θ) / (f √(σ_(i)² - σ²)) at formal σ."""
    kwargs = kwargs_of(how_sigma)
    full = calibrate_intrinsics(views, size, **kwargs)
    plain_kwargs = {**kwargs, "systematic_check": False}
    full_plain = calibrate_intrinsics(views, size, **plain_kwargs) if kwargs["systematic_check"] else full
    factors = full.sigma_scales or {}
    s_full = corner_sigma(full, views)
    z = {k: [] for k in KEYS}
    z_fixed = {k: [] for k in KEYS}
    for left_out in views:
        subset = {n: v for n, v in views.items() if n != left_out}
        sub = calibrate_intrinsics(subset, size, **kwargs)
        sub_plain = calibrate_intrinsics(subset, size, **plain_kwargs) if kwargs["systematic_check"] else sub
        scale = s_full / corner_sigma(sub, subset)
        for k in KEYS:
            var = (scale * sub.sigma[k]) ** 2 - full.sigma[k] ** 2
            z[k].append((getattr(sub, k) - getattr(full, k)) / np.sqrt(var) if var > 0 else np.nan)
            var = ((scale * sub_plain.sigma[k]) ** 2 - full_plain.sigma[k] ** 2) * factors.get(k, 1.0) ** 2
            z_fixed[k].append((getattr(sub, k) - getattr(full, k)) / np.sqrt(var) if var > 0 else np.nan)
    for label, zs in (("own σ", z), ("formal σ x the full set's factors", z_fixed)):
        if label != "own σ" and not kwargs["systematic_check"]:
            break
        rms = {k: float(np.sqrt(np.nanmean(np.square(v)))) for k, v in zs.items()}
        bad = sum(int(np.isnan(v)) for vs in zs.values() for v in vs)
        print(f"{name:12} leave-one-image-out ({len(views)} images), σ {how_sigma}, {label}: RMS (θ_(i)-θ)/√(σ_(i)²-σ²) "
              + "  ".join(f"{k} {v:.2f}" for k, v in rms.items())
              + (f" ({bad} pairs with σ_(i) <= σ left out)" if bad else "") + f"; {_verdict(list(rms.values()))}")


def synthetic(seeds: range, how_sigma: str, sag_mm: float = 0.0) -> None:
    """Known truth, independent corner noise: per seed the 13 views and a random split of them into
    6 and 7, each calibrated; RMS((θ - truth)/σ) per fx, fy, cx, cy (1 if σ is honest) and how
    often the systematic check inflated a σ (a false alarm here: nothing is correlated)."""
    truth = np.array([SYNTHETIC_K[0, 0], SYNTHETIC_K[1, 1], SYNTHETIC_K[0, 2], SYNTHETIC_K[1, 2]])
    rows = {"13 views": [], "halves": []}
    fired = {"13 views": [0, 0, 0], "halves": [0, 0, 0]}      # calibrations with any σ inflated, parameters inflated, tested
    for seed in seeds:
        views = synthetic_views(seed, sag_mm=sag_mm)
        names = list(views)
        order = np.random.default_rng(seed + 1000).permutation(len(names))
        for tag, sub in (("13 views", names), ("halves", [names[i] for i in order[:6]]),
                         ("halves", [names[i] for i in order[6:]])):
            r = calibrate_intrinsics({n: views[n] for n in sub}, (640, 480), **kwargs_of(how_sigma))
            est = np.array([getattr(r, k) for k in KEYS])
            rows[tag].append((est - truth) / np.array([r.sigma[k] for k in KEYS]))
            scales = list((r.sigma_scales or {}).values())
            fired[tag][0] += any(f > 1.0 for f in scales)
            fired[tag][1] += sum(f > 1.0 for f in scales)
            fired[tag][2] += len(scales)
    for tag, z in rows.items():
        z = np.array(z)
        rms = np.sqrt(np.mean(z ** 2, axis=0))
        any_, n_par, n_tested = fired[tag]
        what = f"each view's own sag 1σ {sag_mm:g} mm, noise 0.1 px" if sag_mm else "independent noise 0.1 px"
        print(f"{'synthetic':12} {tag}, {what}, seeds {seeds.start}-{seeds.stop - 1}, σ {how_sigma}: "
              "RMS (θ-truth)/σ " + "  ".join(f"{k} {v:.2f}" for k, v in zip(KEYS, rms))
              + f"  pooled {np.sqrt(np.mean(z ** 2)):.2f}, |z| > 2 {100 * np.mean(np.abs(z) > 2):.1f} %; "
              f"σ inflated in {100 * any_ / len(z):.0f} % of {len(z)} calibrations, "
              f"{100 * n_par / max(n_tested, 1):.1f} % of {n_tested} parameters tested")


def run(name: str, seeds: range, how_sigma: str, sag_mm: float = 0.0) -> None:
    if name == "synthetic":
        synthetic(seeds, how_sigma, sag_mm)
        return
    views, size, how = {"opencv-left": opencv_left, "zhang1998": zhang1998}[name]()
    split_halves(name, views, size, how, seeds, how_sigma)
    leave_one_image_out(name, views, size, how_sigma)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--splits", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=10,
                    help="seeds 0-9 and 50-99 (synthetic: 0-99) chose CLUSTER_TEST_LEVEL: report others")
    ap.add_argument("--sigma", default="inflated",
                    help="plain, inflated (the mfns intrinsics default), sag, weights, or a '+' mix, e.g. sag+inflated")
    ap.add_argument("--data", default="opencv-left,zhang1998", help="opencv-left, zhang1998, synthetic, comma-separated")
    ap.add_argument("--sag-mm", type=float, default=0.0,
                    help="synthetic: each view's board bent by its own random sag of this 1σ (errors shared within a view)")
    ap.add_argument("--test-level", type=float, default=None,
                    help="override solver.intrinsics.CLUSTER_TEST_LEVEL (0.5: inflate whenever the ratio > ~1)")
    args = ap.parse_args()
    if args.test_level is not None:
        import solver.intrinsics

        solver.intrinsics.CLUSTER_TEST_LEVEL = args.test_level
    for name in args.data.split(","):
        run(name, range(args.first_seed, args.first_seed + args.splits), args.sigma, args.sag_mm)


if __name__ == "__main__":
    main()
