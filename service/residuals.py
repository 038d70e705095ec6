"""Residuals of a finished run for the results page: per frame, per camera, and the corner
residual vectors over each camera's image, each figure labelled with what it is.

Two quantities, never mixed:

- ``fit``: the solver's own residual, what result.json holds (``residuals.per_frame`` and
  ``rms_px``; per camera its ``intrinsics.rms_px``): corners against the fitted model, with each
  turntable frame's small reading correction and each free frame's own pose. The top-level
  ``per_frame``/``per_camera`` are these, so a plot of them agrees with the result's tables.
- ``reprediction``: turntable frames re-predicted from the result alone and the recorded
  readings (procedures.guidance.residual_vectors), what a user of the calibration would see; larger
  than the fit by the readings' own error. The ``vectors`` are these (the fit's are not in the
  result). Free frames have no re-prediction without their board pose.

Pixels, RMS per coordinate. Computed once per run (detection of every frame, about a second for
a 63-frame capture) and kept beside the result as ``residuals-v2.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from procedures.guidance import residual_vectors
from solver.dataset import load_dataset, load_result, write_atomic
from solver.pipeline import detect_dataset

CACHE = "residuals-v2.json"
FIT_LABEL = ("fit residual: corners against the fitted model (turntable readings corrected within their "
             "accuracy, free frames at their own pose), as result.json")
REPREDICTION_LABEL = ("re-prediction: turntable frames predicted from the result and the recorded readings "
                      "alone, as a user of the calibration would see them")


def run_residuals(folder: Path) -> dict[str, Any]:
    """``{"fit": {label, rms_px, per_camera: {cid: rms}, per_frame: {id: {camera, kind, rms_px}}},
    "reprediction": {label, rms_px, per_camera, per_frame (turntable frames)},
    "per_frame"/"per_camera": the fit's, "vectors": {id: {camera, width, height, points: [[u, v, du, dv],
    ...]}} of the re-prediction, "vectors_of": "reprediction", "rejected"}``, pixels, with du, dv =
    predicted - observed. DatasetError if the run has no readable result or capture."""
    cached = folder / CACHE
    result_path = folder / "result.json"
    if cached.is_file() and cached.stat().st_mtime >= result_path.stat().st_mtime:
        return json.loads(cached.read_text(encoding="utf-8"))
    result = load_result(result_path)
    dataset = load_dataset(folder / "dataset")
    manifest = dataset.manifest
    sizes = {c.id: (c.width, c.height) for c in manifest.cameras}
    detected = detect_dataset(dataset)
    turntable = {o.frame_id: o.reading_deg for o in detected.observations
                 if o.kind == "turntable" and o.reading_deg is not None and o.camera_id in result.cameras}
    vectors = residual_vectors(result, detected.observations, turntable, kinematics=manifest.turntable.kinematics)
    by_id = {o.frame_id: o for o in detected.observations}
    kinds = {f.id: (f.camera, f.kind) for f in manifest.frames}
    fit_frames = {fid: {"camera": kinds.get(fid, (None, None))[0], "kind": kinds.get(fid, (None, None))[1],
                        "rms_px": float(rms)}
                  for fid, rms in result.residuals.per_frame.items()}
    fit_cameras = {cid: c.intrinsics.rms_px for cid, c in result.cameras.items()}
    re_frames: dict[str, Any] = {}
    vec_out: dict[str, Any] = {}
    squares: dict[str, list[float]] = {}
    for fid, d in vectors.items():
        o = by_id[fid]
        re_frames[fid] = {"camera": o.camera_id, "kind": o.kind, "rms_px": float(np.sqrt(np.sum(d ** 2) / (2 * len(d))))}
        squares.setdefault(o.camera_id, []).extend((d ** 2).ravel().tolist())
        w, h = sizes.get(o.camera_id, (0, 0))
        pts = np.column_stack([np.asarray(o.image_points), d])
        vec_out[fid] = {"camera": o.camera_id, "width": w, "height": h, "points": np.round(pts, 4).tolist()}
    re_cameras = {cid: float(np.sqrt(np.mean(v))) for cid, v in squares.items()}
    all_squares = [x for v in squares.values() for x in v]
    out: dict[str, Any] = {
        "fit": {"label": FIT_LABEL, "rms_px": result.residuals.rms_px, "per_camera": fit_cameras,
                "per_frame": fit_frames},
        "reprediction": {"label": REPREDICTION_LABEL,
                         "rms_px": float(np.sqrt(np.mean(all_squares))) if all_squares else None,
                         "per_camera": re_cameras, "per_frame": re_frames},
        "per_frame": fit_frames, "per_camera": fit_cameras,
        "vectors": vec_out, "vectors_of": "reprediction", "rejected": detected.rejected,
    }
    write_atomic(cached, json.dumps(out).encode())
    return out
