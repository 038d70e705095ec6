"""The joint solve's frame-level check of σ (solver.joint.frame_influences, frame_clustered_covariance,
systematic_check).

Simulated corners of the random station (simulators.capture.simulated_corners, no rendering): with
independent corner noise the check must leave σ alone; with an error shared by all corners of a
frame (as the detector's bias at one pose) the formal σ of the cameras' rotations is too small, and
the checked σ must cover the truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from simulators.capture import simulated_corners
from simulators.scene import load_scenario
from solver.calibrate import calibrate_joint
from solver.dataset import Dataset
from solver.frames import rotation_error_body_deg
from solver.joint import (
    OUTLIER_SIGMA, chi2_upper_quantile, corner_row_scale, frame_influences, levenberg_marquardt,
)
from solver.model import FrameObservation, ParameterLayout
from solver.uncertainty import covariance_document


def station(seed: int, frame_shift_px: float, noise_px: float = 0.01):
    """Manifest (truth) and corners: truth + independent noise + one random 2D shift per frame."""
    manifest, obs = simulated_corners(load_scenario("random", seed), seed, noise_px=noise_px)
    rng = np.random.default_rng(100 + seed)
    obs = [FrameObservation(f.frame_id, f.camera_id, f.kind, f.reading_deg, f.object_points,
                            f.image_points + rng.normal(0.0, frame_shift_px, 2)) for f in obs]
    return manifest, obs


def solved(seed: int, frame_shift_px: float):
    manifest, obs = station(seed, frame_shift_px)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    doc, solution = calibrate_joint(obs, sizes, manifest.gauge)
    return Dataset(root=Path("."), manifest=manifest).truth_result(), doc, solution


def rotation_z(truth, doc) -> tuple[np.ndarray, np.ndarray]:
    """err/σ of every camera's rotation about the body axes: (formal σ, reported σ)."""
    zf, zr = [], []
    for c, cam in doc.cameras.items():
        e = rotation_error_body_deg(np.asarray(cam.rotation_cam_to_body),
                                    np.asarray(truth.cameras[c].rotation_cam_to_body))
        zf.append(e / np.asarray(cam.sigma_formal.rotation_body_deg))
        zr.append(e / np.asarray(cam.sigma.rotation_body_deg))
    return np.concatenate(zf), np.concatenate(zr)


def test_frame_influence_is_the_change_when_the_frame_is_left_out():
    """d_f (no re-solve) against re-solving without frame f at the same corner weights."""
    manifest, obs = station(1, 0.0)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    _, sol = calibrate_joint(obs, sizes, manifest.gauge, systematic=False)
    lay, x = sol.layout, sol.x
    s = np.array([sol.sigma_px_per_camera[c] for c in lay.camera_ids])
    misfit = np.linalg.norm(lay.project(x) - lay.image_points, axis=1)
    inlier = misfit < OUTLIER_SIGMA * s[lay.corner_camera] * np.sqrt(2)
    assert inlier.all()
    D = frame_influences(lay, x, s, inlier, sol.covariance)
    shared = lay.o_readings
    for f in (lay.tt_frames[3], lay.free_frames[2]):
        sub = ParameterLayout(camera_ids=lay.camera_ids, frames=[g for i, g in enumerate(lay.frames) if i != f],
                              gauge=lay.gauge, options=lay.options, C_k_b0=lay.C_k_b0, C_t_w0=lay.C_t_w0)
        drop = np.zeros(lay.size, dtype=bool)
        if f in lay.tt_frames:
            n = lay.tt_frames.index(f)
            drop[lay.o_readings + 2 * n:lay.o_readings + 2 * n + 2] = True
        else:
            n = lay.free_frames.index(f)
            drop[lay.o_free + 6 * n:lay.o_free + 6 * n + 6] = True
        scale = corner_row_scale(sub, s)
        fit = levenberg_marquardt(lambda p: sub.residuals(p, 1.0) * scale,
                                  lambda p, w, r: sub.normal_equations(p, 1.0, w * scale, r / scale), x[~drop])
        actual = fit.x[:shared] - x[:shared]
        sigma = np.sqrt(np.diag(sol.covariance)[:shared])
        # in units of each parameter's σ: the first-order prediction within 2 % of the largest change
        assert np.max(np.abs(D[f, :shared] - actual) / sigma) < 0.02 * np.max(np.abs(actual) / sigma)
        assert np.max(np.abs(actual) / sigma) > 0.05          # the frame mattered: not a vacuous test


def test_independent_corner_noise_leaves_sigma_alone():
    for seed in (1, 2):
        _, doc, sol = solved(seed, 0.0)
        assert all(f == (1.0, 1.0, 1.0) for f in sol.systematic.factor.values()), sol.systematic.ratio
        assert all(0.7 < r < 1.4 for r in sol.systematic.ratio.values()), sol.systematic.ratio
        assert sol.covariance is sol.covariance_formal
        for cam in doc.cameras.values():
            assert cam.sigma.rotation_body_deg == cam.sigma_formal.rotation_body_deg


def test_a_shared_frame_error_is_found_and_covered():
    """0.03 px shift per frame on 0.01 px noise: the formal σ misses it, the checked σ covers the truth."""
    zf, zr, ratios = [], [], []
    for seed in (1, 2):
        truth, doc, sol = solved(seed, 0.03)
        f, r = rotation_z(truth, doc)
        zf.append(f), zr.append(r)
        ratios += list(sol.systematic.ratio.values())
        assert all(max(v) > 1.0 for v in sol.systematic.factor.values())
        assert any("frame-level check" in w for w in doc.warnings)
        check = json.loads(doc.model_dump_json())["systematic_check"]
        assert check["method"] == "frame-clustered sandwich (CR2)" and set(check["factor"]) == set(doc.cameras)
    zf, zr = np.concatenate(zf), np.concatenate(zr)
    assert min(ratios) > 3.0
    assert np.abs(zf).max() > 4.0                      # the formal σ: far too small somewhere
    assert np.abs(zr).max() < 3.0                      # the checked σ covers every component
    assert 0.4 < np.sqrt(np.mean(zr ** 2)) < 1.3


def test_unchecked_solve_is_the_formal_one():
    manifest, obs = station(1, 0.03)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    doc, sol = calibrate_joint(obs, sizes, manifest.gauge, systematic=False)
    assert sol.systematic is None and "systematic_check" not in json.loads(doc.model_dump_json())
    assert sol.covariance is sol.covariance_formal


def test_the_chi2_quantile_without_scipy_is_scipys():
    from scipy.special import chdtri

    for dof in (3, 6, 9, 30, 60, 120):
        assert chi2_upper_quantile(dof, 0.01) == pytest.approx(float(chdtri(dof, 0.01)), rel=2.5e-3)


def test_the_sidecar_keeps_the_formal_sigma_and_budgets_the_added_part():
    """covariance.json: σ after the check, the formal σ beside it, and the budget's corner_correlated
    part making up the difference (corner_noise, turntable_readings and it sum to the reported σ)."""
    manifest, obs = station(1, 0.03)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    doc, sol = calibrate_joint(obs, sizes, manifest.gauge)
    cov = covariance_document(sol, sizes)
    names = [p["name"] for p in cov["parameters"]]
    sigma = np.sqrt(np.diag(np.asarray(cov["covariance"])))
    formal = np.asarray(cov["sigma_formal"])
    assert cov["systematic_check"]["inflated"] == sorted(doc.cameras)
    for cid, cam in doc.cameras.items():
        for n, axis in enumerate(("X_b", "Y_b", "Z_b")):
            i = names.index(f"{cid}.C_k^b.{axis}")
            assert sigma[i] == pytest.approx(cam.sigma.rotation_body_deg[n], rel=1e-9)
            assert formal[i] == pytest.approx(cam.sigma_formal.rotation_body_deg[n], rel=1e-9)
            assert sigma[i] >= formal[i] * (1 - 1e-12)
    assert np.max(sigma / formal) > 3.0
    for row, s in zip(cov["budget"]["parameters"], sigma):
        b = row["budget"]
        assert np.sqrt(b["corner_noise"] ** 2 + b["turntable_readings"] ** 2 + b["corner_correlated"] ** 2) == \
            pytest.approx(s, rel=1e-6, abs=1e-12)


def toy_gram(J_frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """A linear model y = J θ + e, e ~ N(0, I), its rows grouped in frames: (Σ, the exact E[g_f g_gᵀ] of
    the CR2 scores g_f = Σ J_fᵀ (I - H_f)^-½ r_f, the per-frame maps e -> g_f), by brute force."""
    J = np.vstack(J_frames)
    S = np.linalg.inv(J.T @ J)
    M = np.eye(len(J)) - J @ S @ J.T                      # r = M e
    maps, start = [], 0
    for Jf in J_frames:
        n = len(Jf)
        ev, Q = np.linalg.eigh(np.eye(n) - Jf @ S @ Jf.T)
        maps.append(S @ Jf.T @ (Q / np.sqrt(ev)) @ Q.T @ M[start:start + n])
        start += n
    G = np.vstack(maps)
    return S, G @ G.T, maps


def test_the_effective_dof_counts_the_frames_and_their_balance():
    """Frames of equal information: h is 3 (F - 1), the nominal count; one frame carrying most of
    the information: h falls, and Pearson's fit matches the true 99 % quantile and mean of T."""
    from solver.joint import _null_moments, _pearson

    F = 8
    equal = [np.eye(3) for _ in range(F)]
    S, gram, _ = toy_gram(equal)
    ev, Q = np.linalg.eigh(S)
    h, mean, scale = _pearson(_null_moments(gram, (Q / np.sqrt(ev)) @ Q.T, [0, 1, 2], 3))
    assert h == pytest.approx(3 * (F - 1), rel=1e-5) and mean == pytest.approx(3.0, rel=1e-9)

    rng = np.random.default_rng(3)
    unequal = [rng.normal(size=(4, 3)) * (6.0 if f == 0 else 1.0) for f in range(F)]
    S, gram, maps = toy_gram(unequal)
    ev, Q = np.linalg.eigh(S)
    h, mean, scale = _pearson(_null_moments(gram, (Q / np.sqrt(ev)) @ Q.T, [0, 1, 2], 3))
    assert h < 0.6 * 3 * (F - 1)
    assert mean == pytest.approx(3.0, rel=1e-9)           # CR2: E[tr(A⁻¹ C)] = 3 however unequal
    e = rng.normal(size=(sum(len(j) for j in unequal), 40000))
    Ainv = np.linalg.inv(S)
    T = sum(np.einsum("in,ij,jn->n", g, Ainv, g) for g in (m @ e for m in maps))
    q_fit = mean + scale * (chi2_upper_quantile(h, 0.01) - h)
    assert np.mean(T) == pytest.approx(3.0, rel=0.02)
    assert q_fit == pytest.approx(np.quantile(T, 0.99), rel=0.04)
    assert np.mean(T > q_fit) < 0.013                      # the 1 % test holds its level
    assert np.mean(T > 3.0 / (3 * (F - 1)) * chi2_upper_quantile(3 * (F - 1), 0.01)) > 0.02   # the nominal dof did not


def test_the_score_gram_of_a_station_sums_to_the_formal_covariance():
    """clustered_score_gram's frame blocks add up to the formal rotation covariance (CR2's unbiasedness:
    E[tr(A⁻¹ C)] = 3), and each camera's effective dof is positive and below 3 x its frames."""
    from solver.joint import SYSTEMATIC_OFFSETS, clustered_score_gram

    manifest, obs = station(1, 0.0)
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    _, sol = calibrate_joint(obs, sizes, manifest.gauge)
    lay, x = sol.layout, sol.x
    s = np.array([sol.sigma_px_per_camera[c] for c in lay.camera_ids])
    inlier = np.linalg.norm(lay.project(x) - lay.image_points, axis=1) < OUTLIER_SIGMA * s[lay.corner_camera] * np.sqrt(2)
    rot = [lay.camera_offset(k) + o for k in range(len(lay.camera_ids)) for o in SYSTEMATIC_OFFSETS]
    gram = clustered_score_gram(lay, x, s, inlier, sol.covariance_formal, rot)
    p = len(rot)
    total = sum(gram[f * p:(f + 1) * p, f * p:(f + 1) * p] for f in range(len(lay.frames)))
    A = sol.covariance_formal[np.ix_(rot, rot)]
    assert np.max(np.abs(total - A)) < 1e-6 * np.max(np.abs(A))
    assert all(0.0 < h < 3 * len(lay.frames) for h in sol.systematic.dof.values())
