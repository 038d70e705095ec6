"""Paper Section 3 (eqs. 4-10, Table 1, Figures 4-6): Monte Carlo pixel error curves."""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli.analysis_commands import register
from solver.error_analysis import (
    GROUPS, BeaconDistribution, Curve, euler213_matrices, jacobian_u, linear_slope, monte_carlo_pixel_error,
    paper_claim, pixel_errors, section3_curves, to_csv, to_svg,
)
from solver.frames import euler213_to_matrix

IN_IMAGE = BeaconDistribution(in_image=True)


def test_euler213_matches_conventions():
    rng = np.random.default_rng(1)
    ang = rng.uniform(-170, 170, (5, 3))
    C = euler213_matrices(*np.radians(ang).T)
    for a, c in zip(ang, C):
        np.testing.assert_allclose(c, euler213_to_matrix(a), atol=1e-12)


@pytest.mark.parametrize("group", GROUPS)
def test_jacobian_matches_finite_differences(group):
    P = BeaconDistribution(y_range=(0.0, 1000.0)).sample(np.random.default_rng(2), 50)
    J = jacobian_u(group, P)
    h = 1e-6
    for k in range(3):
        d = np.zeros((50, 3))
        d[:, k] = h
        fd = (pixel_errors(group, P, d) - pixel_errors(group, P, -d)) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-6)


def test_beacon_sampling_ranges():
    P = BeaconDistribution().sample(np.random.default_rng(0), 1000)
    assert P.shape == (1000, 3) and np.all(P[:, 1] == 0) and P[:, 2].min() >= 100 and P[:, 0].max() <= 1000
    Q = IN_IMAGE.sample(np.random.default_rng(0), 1000)
    u = 1600 * Q[:, 0] / Q[:, 2] + 640
    assert Q.shape == (1000, 3) and u.min() >= 0 and u.max() < 1280


@pytest.mark.parametrize("beacons", [BeaconDistribution(), IN_IMAGE, BeaconDistribution(y_range=(0.0, 1000.0))])
@pytest.mark.parametrize("group", GROUPS)
def test_mc_agrees_with_first_order_and_is_linear(group, beacons):
    small = {"beacon": 0.05, "position": 0.05, "attitude": 0.01}[group]
    c = monte_carlo_pixel_error(group, np.array([0.0, small, 2 * small]), trials=100_000, seed=3, beacons=beacons)
    assert c.rms_px[0] == 0.0
    assert c.rms_px[1] / small == pytest.approx(c.slope_linear, rel=0.03)
    assert c.rms_px[1] / small == pytest.approx(c.extra["slope_linear_same_beacons"], rel=0.03)
    assert c.rms_px[2] / c.rms_px[1] == pytest.approx(2.0, rel=0.01)


@pytest.mark.parametrize("group", GROUPS)
def test_mc_equals_first_order_trial_by_trial_at_small_levels(group):
    """Free of sampling noise: the exact du of each trial against J . delta on the same draws."""
    rng = np.random.default_rng(4)
    P = BeaconDistribution(y_range=(0.0, 1000.0)).sample(rng, 10_000)
    small = 0.01 if group != "attitude" else np.radians(0.005)
    delta = small * rng.standard_normal((10_000, 3))
    exact = pixel_errors(group, P, delta)
    first = np.sum(jacobian_u(group, P) * delta, axis=1)
    assert np.sqrt(np.mean(exact**2)) == pytest.approx(np.sqrt(np.mean(first**2)), rel=0.005)


def test_section3_curves_fast_linear_and_monotone():
    t0 = time.perf_counter()
    curves = section3_curves()
    assert time.perf_counter() - t0 < 1.0
    assert set(curves) == set(GROUPS)
    for g, c in curves.items():
        assert isinstance(c, Curve) and len(c.levels) == 11 and c.trials == 10_000
        assert c.unit == ("deg" if g == "attitude" else "mm")
        assert np.all(np.diff(c.rms_px) > 0)
        assert c.r_squared() > 0.99
        assert c.slope_fit() == pytest.approx(c.slope_linear, rel=0.10)   # heavy-tailed with Table 1's range
    # with R = I, t = 0 eqs. (7) and (8) are one function: same first-order slope
    assert curves["beacon"].slope_linear == curves["position"].slope_linear


def test_paper_claim_in_image_is_several_pixels():
    claim = paper_claim(section3_curves(beacons=IN_IMAGE))
    assert 2.0 < claim["position_mc_px"] < 6.0
    assert 3.0 < claim["attitude_mc_px"] < 7.0
    # on the optic axis du/dtheta = alpha: 0.17 deg -> 1600 * 0.17 pi / 180 = 4.75 px, a lower bound
    assert claim["attitude_linear_px"] > 1600 * np.radians(0.17)


def test_csv_and_svg():
    c = monte_carlo_pixel_error("attitude", trials=2000)
    lines = to_csv(c).strip().splitlines()
    assert lines[0] == "level_deg,rms_px,linear_px" and len(lines) == 12
    assert float(lines[-1].split(",")[0]) == pytest.approx(0.5)
    svg = to_svg(c, "attitude & <test>")
    root = ET.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    texts = [t.text for t in root.iter(ns + "text")]
    assert "attitude & <test>" in texts and any("RMS pixel error" in (t or "") for t in texts)
    assert len(list(root.iter(ns + "circle"))) == 11
    assert root.find(f"{ns}polyline") is not None


def test_cli_error_analysis(tmp_path):
    app = typer.Typer()

    @app.callback()
    def _main() -> None:
        """test app"""

    register(app)
    res = CliRunner().invoke(app, ["error-analysis", "--out", str(tmp_path / "out"), "--trials", "2000", "--seed", "1"])
    assert res.exit_code == 0, res.output
    for g in GROUPS:
        assert (tmp_path / "out" / f"{g}.csv").read_text().startswith("level_")
        ET.fromstring((tmp_path / "out" / f"{g}.svg").read_text())
    assert "0.17 deg" in res.output and "sweep took" in res.output and "attitude error (deg)" in res.output
