"""LED beacon detection: compact bright blobs with intensity-weighted sub-pixel centroids.

Pixels follow OpenCV (the centre of the top-left pixel is (0, 0)); intensities are the
image's digital numbers (DN), 8- or 16-bit. Nothing here knows which beacon a blob is:
correspondence is solver/navigation.py's job.

Method, per image:

1. A white top-hat (image minus its morphological opening by a disc of ``tophat_px``) keeps
   peaks narrower than the disc and removes wide bright areas (a board's white squares, a lit
   wall), so LED blobs stand out on any background.
2. Pixels whose top-hat exceeds ``threshold`` form connected components; a component is a
   candidate when its area and extent fit an LED (``min_area_px`` .. ``max_extent_px``).
3. The centroid is the intensity-weighted mean over a square window around the component,
   weights = image minus the window border's median (clipped at 0), on the original image
   (not the top-hat, which flattens the blob's top). The window is re-centred on the
   centroid and the mean taken again (``iterations``), so the window ends up symmetric
   about the blob and its truncation adds no bias.
4. Saturation: a blob with pixels at the sensor's top value is flagged ``saturated``. Its
   clipped plateau is symmetric about the centre, so the weighted centroid stays unbiased;
   the window grows with the component (a bloomed blob gets a larger window).
5. A blob whose centroid lies within ``border_px`` of the image edge is dropped (cut by the edge).

Measured (tests/test_beacons.py's ``errors``: 25 images of four pixel-integrated Gaussian
blobs of σ 2 px, the renderer's LEDs, peak 152 DN over a 90 DN background, 1 DN read noise):
0.0087 px RMS per coordinate; at 4x the peak (about 23 saturated pixels per blob) 0.0058 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class BlobSettings:
    """Detection settings; DN on the 8-bit scale (scaled by 257 for 16-bit images), sizes in px."""

    threshold: float = 25.0
    """Top-hat level (DN) a pixel must exceed to belong to a blob."""
    tophat_px: int = 21
    """Side of the opening square: wider bright areas are background."""
    min_area_px: int = 3
    max_extent_px: int = 40
    """Largest bounding-box side of a blob's thresholded pixels."""
    min_window_px: int = 7
    """Least half-width of the centroid window."""
    iterations: int = 3
    border_px: float = 4.0
    """Blobs whose centroid lies nearer the image edge are dropped: the edge cuts them, biasing the centroid."""
    saturation_dn: float | None = None
    """Top value of the sensor; None: 255 for uint8, 65535 for uint16, the image maximum otherwise."""


@dataclass(frozen=True)
class Blob:
    """One detected blob: centroid (u, v) px, flux (DN·px above background), peak DN, area px."""

    u: float
    v: float
    flux: float
    peak: float
    area: int
    saturated: bool
    saturated_px: int

    @property
    def uv(self) -> NDArray[np.float64]:
        return np.array([self.u, self.v])


def _scale(image: NDArray) -> float:
    return 257.0 if image.dtype == np.uint16 else 1.0


def _top(image: NDArray, settings: BlobSettings) -> float:
    if settings.saturation_dn is not None:
        return float(settings.saturation_dn) * _scale(image)
    if image.dtype == np.uint8:
        return 255.0
    if image.dtype == np.uint16:
        return 65535.0
    return float(np.max(image))


NOISE_CUT = 3.0
"""Weights start this many noise σ (from the window border's MAD) above the background: pixels of
pure noise then carry no weight, and the weighted region is a disc about the blob's centre."""


def weighted_centroid(image: NDArray, u0: float, v0: float, half: int, iterations: int = 3
                      ) -> tuple[float, float, float]:
    """Intensity-weighted centroid (u, v) px and flux (DN·px) in a (2 half + 1)² window about (u0, v0).

    Weights are the image less the median of the window's border pixels, clipped at 0; the
    window is re-centred on the result ``iterations`` times. Returns NaNs if it has no weight.
    """
    h, w = image.shape
    u, v, flux = float(u0), float(v0), 0.0
    for _ in range(max(1, iterations)):
        cu, cv_ = int(round(u)), int(round(v))
        x0, x1 = max(cu - half, 0), min(cu + half + 1, w)
        y0, y1 = max(cv_ - half, 0), min(cv_ + half + 1, h)
        win = image[y0:y1, x0:x1].astype(np.float64)
        if win.size == 0:
            return float("nan"), float("nan"), 0.0
        border = np.concatenate([win[0], win[-1], win[1:-1, 0], win[1:-1, -1]])
        level = np.median(border)
        noise = 1.4826 * np.median(np.abs(border - level))
        wt = np.clip(win - level - NOISE_CUT * noise, 0.0, None)
        flux = float(wt.sum())
        if flux <= 0:
            return float("nan"), float("nan"), 0.0
        u = float((wt.sum(axis=0) @ np.arange(x0, x1)) / flux)
        v = float((wt.sum(axis=1) @ np.arange(y0, y1)) / flux)
    return u, v, flux


def detect_blobs(image: NDArray, settings: BlobSettings | None = None) -> list[Blob]:
    """LED blobs in a grey image (uint8, uint16 or float DN), brightest first."""
    st = settings or BlobSettings()
    if image.ndim != 2:
        raise ValueError(f"want a 2-D grey image, got shape {image.shape}")
    scale = _scale(image)
    top = _top(image, st)
    work = image.astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (st.tophat_px, st.tophat_px))
    tophat = cv2.morphologyEx(work, cv2.MORPH_TOPHAT, kernel)
    mask = (tophat > st.threshold * scale).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs: list[Blob] = []
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if area < st.min_area_px or max(bw, bh) > st.max_extent_px:
            continue
        sub = work[y:y + bh, x:x + bw]
        sel = labels[y:y + bh, x:x + bw] == k
        peak_idx = np.argmax(np.where(sel, sub, -np.inf))
        pv, pu = np.unravel_index(peak_idx, sub.shape)
        half = max(st.min_window_px, int(np.ceil(1.5 * max(bw, bh))))
        u, v, flux = weighted_centroid(image, x + pu, y + pv, half, st.iterations)
        h, w = image.shape
        if not np.isfinite(u) or min(u, v, w - 1 - u, h - 1 - v) < st.border_px:
            continue
        sat = int(np.count_nonzero(sel & (sub >= top)))
        blobs.append(Blob(u=u, v=v, flux=flux / scale, peak=float(sub[pv, pu]) / scale, area=int(area),
                          saturated=sat > 0, saturated_px=sat))
    blobs.sort(key=lambda b: -b.flux)
    return _merge_duplicates(blobs)


def _merge_duplicates(blobs: list[Blob], distance_px: float = 2.0) -> list[Blob]:
    """Drop a blob whose centroid is within ``distance_px`` of a brighter one (one LED split by noise)."""
    kept: list[Blob] = []
    for b in blobs:
        if all(np.hypot(b.u - k.u, b.v - k.v) > distance_px for k in kept):
            kept.append(b)
    return kept


def blob_centroids(image: NDArray, settings: BlobSettings | None = None) -> NDArray[np.float64]:
    """(N, 2) centroids (u, v) px of the image's LED blobs, brightest first."""
    blobs = detect_blobs(image, settings)
    return np.array([[b.u, b.v] for b in blobs], dtype=float).reshape(-1, 2)


__all__ = ["Blob", "BlobSettings", "blob_centroids", "detect_blobs", "weighted_centroid"]
