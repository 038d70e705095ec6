"""The systematic check's view-clustered σ (solver.intrinsics.view_cluster_ratios): quiet and
unbiased on independent corner noise, covering the truth when errors are shared within a view."""

from __future__ import annotations

import numpy as np
import pytest

from simulators.plain_views import IMAGE_SIZE, TRUTH, synthetic_views
from solver.intrinsics import calibrate_intrinsics, cluster_test_scales, view_cluster_ratios

SIZE = IMAGE_SIZE
_views = synthetic_views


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
