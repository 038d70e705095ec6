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


# --- navigation error analysis (issue 7) ---------------------------------------------------------

from solver.error_analysis import (  # noqa: E402
    calibration_needed, calibration_sigma_vector, evaluate_layout, heading_pose, paper_beacons, paper_rig,
    propagate_linear, propagate_monte_carlo, ring_layout, survey_sigma_needed, with_calibration_sigma,
)
from solver.navigation import BeaconMap, beacons_csv, predicted_covariance, visible_beacons  # noqa: E402

PROPOSED = dict(n_ring=14, ring_heights_mm=(-20.0, 180.0), n_top=3, top_radius_mm=150.0)
"""The layout design_layout picks for the paper's frame (bench/error_analysis_layout.py)."""


@pytest.mark.parametrize("layout,psi", [("paper", 30.0), ("paper", 20.0), ("proposed", 0.0)])
def test_linearised_and_monte_carlo_propagation_agree(layout, psi):
    rig = with_calibration_sigma(paper_rig(), calibration_sigma_vector(0.1, 0.6, 0.5, 0.5))
    beacons = paper_beacons() if layout == "paper" else BeaconMap.from_arrays(ring_layout(**PROPOSED).positions_mm, 0.4)
    pose = heading_pose(psi)
    vis = visible_beacons(rig, beacons, pose, 20.0)
    lin = propagate_linear(rig, beacons, pose, vis)
    mc = propagate_monte_carlo(rig, beacons, pose, vis, trials=3000, seed=2)
    ratio = np.r_[mc.sigma_rotation_deg / lin.sigma_rotation_deg, mc.sigma_position_mm / lin.sigma_position_mm]
    # MC σ from 3000 trials carries about 1.3 % sampling error
    assert np.all(np.abs(ratio - 1.0) < 0.06), ratio
    # with the calibration exact, the linearisation is the navigation solver's own covariance
    exact = with_calibration_sigma(rig, np.zeros(15))
    np.testing.assert_allclose(propagate_linear(exact, beacons, pose, vis).covariance,
                               predicted_covariance(exact, beacons, pose, vis), rtol=1e-6)
    # the calibration's share is real: here it is larger than the beacons'
    assert np.all(lin.sigma_position_mm > propagate_linear(exact, beacons, pose, vis).sigma_position_mm * 1.2)


def test_paper_layout_coverage_matches_the_rendered_experiment():
    rep = evaluate_layout(paper_rig(), paper_beacons(), "paper", np.arange(0.0, 360.0, 10.0), margin_px=4.0)
    counts = [h.n_beacons for h in rep.headings]
    assert sum(c >= 3 for c in counts) == 19 and max(counts) == 4 and rep.min_beacons == 1
    assert not rep.meets()


def test_proposed_layout_meets_the_targets_where_the_paper_does_not():
    rig = paper_rig()
    hs = np.arange(0.0, 360.0, 10.0)
    rep = evaluate_layout(rig, ring_layout(**PROPOSED), "proposed", hs, beacon_sigma_mm=0.4)
    assert rep.min_beacons >= 4 and rep.min_cameras >= 2
    assert np.all(rep.worst_position_mm <= 0.5) and np.all(rep.worst_rotation_deg <= 0.05)
    assert rep.meets()


def test_survey_and_calibration_accuracy_needed_are_the_boundaries():
    rig = paper_rig()
    hs = np.arange(0.0, 360.0, 30.0)
    b = ring_layout(**PROPOSED)
    s = survey_sigma_needed(rig, b, 0.1, 0.01, headings_deg=hs)
    at = evaluate_layout(rig, b, "", hs, s)
    above = evaluate_layout(rig, b, "", hs, 1.02 * s)
    assert np.all(at.worst_position_mm <= 0.1 + 1e-9) and np.all(at.worst_rotation_deg <= 0.01 + 1e-9)
    assert np.any(above.worst_position_mm > 0.1) or np.any(above.worst_rotation_deg > 0.01)
    b4 = BeaconMap.from_arrays(b.positions_mm, 0.4)
    c = calibration_needed(rig, b4, 0.5, 0.05, headings_deg=hs)
    rg = with_calibration_sigma(rig, calibration_sigma_vector(c["rotation_deg"], c["position_mm"]))
    rep = evaluate_layout(rg, b4, "", hs, include_calibration=True)
    assert np.max(rep.worst_position_mm) == pytest.approx(0.5, rel=1e-3) or \
        np.max(rep.worst_rotation_deg) == pytest.approx(0.05, rel=1e-3)
    assert np.all(c["paper_requirement_position_mm"] > c["floor_position_mm"])


def test_cli_error_analysis_evaluates_a_beacon_layout(tmp_path):
    app = typer.Typer()

    @app.callback()
    def _main() -> None:
        """test app"""

    register(app)
    (tmp_path / "ring.csv").write_text(beacons_csv(ring_layout(**PROPOSED)))
    res = CliRunner().invoke(app, ["error-analysis", "--out", str(tmp_path / "out"), "--beacons",
                                   str(tmp_path / "ring.csv"), "--step-deg", "10"])
    assert res.exit_code == 0, res.output
    assert "paper Table 4" in res.output and "ring.csv" in res.output and "survey 1σ needed" in res.output
    import json
    doc = json.loads((tmp_path / "out" / "navigation-analysis.json").read_text())
    ring = doc["layouts"]["ring.csv"]
    assert ring["min_beacons"] >= 4 and ring["headings_ge3"] == 36
    assert doc["layouts"]["paper Table 4"]["headings_ge3"] < 36
