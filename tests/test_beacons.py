"""LED beacon detection (solver/beacons.py): sub-pixel centroids against the rendered truth."""

from __future__ import annotations

import numpy as np
import pytest

from simulators.render import BEACON_PEAK, BEACON_SIGMA_PX, FULL_SCALE_DN, Renderer, add_gaussian_spot
from simulators.scene import load_scenario
from solver.beacons import BlobSettings, detect_blobs, weighted_centroid

CENTRES = np.array([[60.0, 60.0], [220.0, 70.0], [80.0, 230.0], [230.0, 230.0]])


def synthetic(rng: np.random.Generator, gain: float, background: float = 90.0, dtype=np.uint8,
              white_patch: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A 300 x 300 image with four renderer-like LED blobs (σ 2 px) at jittered centres, 1 DN read noise."""
    img = np.full((300, 300), background)
    if white_patch:
        img[120:200, 100:200] = 210.0  # a board's white square: wide, not a blob
    centres = CENTRES + rng.uniform(-10, 10, CENTRES.shape)
    for c in centres:
        add_gaussian_spot(img, c, BEACON_SIGMA_PX, (BEACON_PEAK * FULL_SCALE_DN - background) * gain)
    img = np.minimum(img, FULL_SCALE_DN) + rng.standard_normal(img.shape)
    if dtype == np.uint16:
        return np.clip(np.rint(img * 257), 0, 65535).astype(np.uint16), centres
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), centres


def errors(gain: float, trials: int = 25, **kw) -> tuple[np.ndarray, list]:
    rng = np.random.default_rng(5)
    errs, blobs_all = [], []
    for _ in range(trials):
        img, centres = synthetic(rng, gain, **kw)
        blobs = detect_blobs(img)
        assert len(blobs) == len(centres)
        for c in centres:
            b = min(blobs, key=lambda b: np.hypot(b.u - c[0], b.v - c[1]))
            errs.append([b.u - c[0], b.v - c[1]])
            blobs_all.append(b)
    return np.array(errs), blobs_all


def test_centroids_are_sub_pixel_at_nominal_exposure():
    e, blobs = errors(1.0)
    rms = np.sqrt(np.mean(e ** 2))
    assert rms < 0.015 and np.abs(e).max() < 0.05          # measured 0.0087 px RMS
    assert not any(b.saturated for b in blobs)


def test_saturated_blobs_keep_their_centroid():
    e, blobs = errors(4.0)
    rms = np.sqrt(np.mean(e ** 2))
    assert all(b.saturated and b.saturated_px > 5 for b in blobs)
    assert rms < 0.015                                       # measured 0.0058 px RMS


def test_sixteen_bit_images_and_wide_bright_areas():
    rng = np.random.default_rng(2)
    img, centres = synthetic(rng, 1.0, dtype=np.uint16, white_patch=True)
    blobs = detect_blobs(img)
    assert len(blobs) == 4                                   # the white patch is not a blob
    for c in centres:
        assert min(np.hypot(b.u - c[0], b.v - c[1]) for b in blobs) < 0.05


def test_weighted_centroid_of_an_empty_window_is_nan():
    u, v, flux = weighted_centroid(np.zeros((20, 20)), 10, 10, 5)
    assert np.isnan(u) and flux == 0.0


def test_rendered_navigation_frame_centroids_match_the_truth_projection():
    sc = load_scenario("paper-navigation")
    renderer = Renderer(sc)
    true = sc.true_beacons_w(3)
    rng = np.random.default_rng(0)
    found = 0
    for cid in ("x", "y", "z"):
        C, r = sc.navigation_camera_pose(cid, 30.0)
        img = renderer.render(cid, C, r, rng, beacons_w=true)
        cam = sc.camera(cid).pinhole
        uv, front = cam.project_world(true, C, r)
        inside = front & cam.inside(uv, margin_px=8)
        blobs = detect_blobs(img, BlobSettings())
        assert len(blobs) == int(inside.sum())
        for p in uv[inside]:
            d = min(np.hypot(b.u - p[0], b.v - p[1]) for b in blobs)
            assert d < 0.05
            found += 1
    assert found == 4
