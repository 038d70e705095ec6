"""The systematic check's view-clustered σ (solver.intrinsics.view_cluster_ratios): quiet and
unbiased on independent corner noise, covering the truth when errors are shared within a view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from solver.board_shape import BoardExtent, warp
from solver.dataset import CheckerboardSpec
from solver.intrinsics import calibrate_intrinsics, cluster_test_scales, view_cluster_ratios

K = np.array([[533.0, 0.0, 342.0], [0.0, 533.2, 235.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.28, 0.1, 0.001, -0.0005, 0.0])
TRUTH = {"fx": 533.0, "fy": 533.2, "cx": 342.0, "cy": 235.0}
SIZE = (640, 480)


def _views(seed: int, noise_px: float = 0.1, sag_mm: float = 0.0, n_views: int = 13) -> dict:
    """opencv-left's geometry made up (bench/cross_validation.py's synthetic set); with ``sag_mm``
    each view's board bent by its own random sag (1σ ``sag_mm`` at the centre), an error every
    corner of that view shares and no pose absorbs, while the calibration takes the board flat."""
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


def test_cluster_ratios_are_unbiased_and_quiet_on_independent_noise():
    """Independent corner noise: the CR2 sandwich's variance matches the formal one on average
    (reached: mean ratio² 0.95 over 8 seeds x fx, fy, cx, cy) and the test at 10 % inflates about
    as often as its level says (reached: 4 of 72 parameters, 5.6 %; degrees of freedom 5.6-10.3)."""
    ratios2, fired, dofs = [], [], []
    for seed in range(8):
        views = _views(seed)
        r = calibrate_intrinsics(views, SIZE)
        ratio, dof = view_cluster_ratios(r, views)
        assert set(ratio) == set(dof) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
        ratios2 += [ratio[k] ** 2 for k in TRUTH]
        dofs += [dof[k] for k in TRUTH]
        fired += [f > 1.0 for f in cluster_test_scales(ratio, dof).values()]
    assert 0.8 < np.mean(ratios2) < 1.2
    assert np.mean(fired) < 0.15
    assert 1.0 < min(dofs) and max(dofs) < 13.0                     # at most the number of views


def test_check_covers_the_truth_when_errors_are_shared_within_views():
    """Each view's board bent its own way (0.5 mm 1σ sag), calibrated flat: the formal σ is far too
    small (reached: RMS(err/σ) 3.47 over 4 seeds x fx, fy, cx, cy); with the check σ covers the
    truth (reached: 1.06), the estimates are untouched and every inflated σ is its factor times the
    formal one."""
    plain_z, checked_z = [], []
    for seed in range(4):
        views = _views(seed, sag_mm=0.5)
        plain = calibrate_intrinsics(views, SIZE)
        checked = calibrate_intrinsics(views, SIZE, systematic_check=True)
        assert checked.fx == plain.fx and checked.cx == plain.cx
        assert set(checked.sigma_scales) == set(checked.view_cluster_ratios)
        assert max(checked.sigma_scales.values()) > 1.5
        plain_z += [(getattr(plain, k) - v) / plain.sigma[k] for k, v in TRUTH.items()]
        checked_z += [(getattr(checked, k) - v) / checked.sigma[k] for k, v in TRUTH.items()]
        for k, f in checked.sigma_scales.items():
            assert checked.sigma[k] == pytest.approx(f * plain.sigma[k], rel=1e-3)
    rms = lambda z: float(np.sqrt(np.mean(np.square(z))))  # noqa: E731
    assert rms(plain_z) > 2.0
    assert 0.7 < rms(checked_z) < 1.5


def test_cluster_test_threshold():
    """ν·ratio² against χ²_ν's 90 % quantile: ν = 5 puts the limit at √(9.236/5) = 1.359."""
    assert cluster_test_scales({"cx": 1.35, "cy": 1.37}, {"cx": 5.0, "cy": 5.0}) == {"cx": 1.0, "cy": 1.37}
    assert cluster_test_scales({"cx": 1.35}, {"cx": 5.0}, level=0.2)["cx"] == 1.35     # 80 %: limit 1.21
    assert cluster_test_scales({"fx": 1.5}, {"fx": 2.0}) == {"fx": 1.0}                 # ν = 2: limit 1.517


def test_fixed_aspect_ratio_and_fixed_terms():
    views = _views(3)
    r = calibrate_intrinsics(views, SIZE, fix_aspect_ratio=True, fix_k3=True, zero_tangent=True)
    ratio, dof = view_cluster_ratios(r, views)
    assert set(ratio) == {"fx", "fy", "cx", "cy", "k1", "k2"}       # fixed terms are not tested
    assert ratio["fx"] == ratio["fy"] and dof["fx"] == dof["fy"]
    assert 0.5 < ratio["cx"] < 1.5
