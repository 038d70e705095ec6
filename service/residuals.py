"""Residuals of a finished run for the results page: per frame, per camera, and the corner
residual vectors over each camera's image.

Turntable frames are re-predicted from the result alone (the turntable readings and the
calibrated rig: procedures.guidance.residual_vectors), so these are the residuals a user of the
calibration would see, not the solver's internal ones. Free frames have no prediction without
their board pose and appear in ``per_frame`` with the solver's figure only. Computed once
per run (detection of every frame, about a second for a 63-frame capture) and kept beside
the result as ``residuals.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from procedures.guidance import residual_vectors
from solver.dataset import load_dataset, load_result, write_atomic
from solver.pipeline import detect_dataset

CACHE = "residuals.json"


def run_residuals(folder: Path) -> dict[str, Any]:
    """``{"per_frame": {id: {camera, kind, rms_px}}, "per_camera": {cid: rms_px},
    "vectors": {id: {camera, width, height, points: [[u, v, du, dv], ...]}}}``, pixels, with
    du, dv = predicted - observed. DatasetError if the run has no readable result or capture."""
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
    out: dict[str, Any] = {"per_frame": {}, "per_camera": {}, "vectors": {}, "rejected": detected.rejected}
    squares: dict[str, list[float]] = {}
    for o in detected.observations:
        rms = result.residuals.per_frame.get(o.frame_id)
        if o.frame_id in vectors:
            d = vectors[o.frame_id]
            rms = float(np.sqrt(np.sum(d ** 2) / (2 * len(d))))
            squares.setdefault(o.camera_id, []).extend((d ** 2).ravel().tolist())
            w, h = sizes.get(o.camera_id, (0, 0))
            pts = np.column_stack([np.asarray(by_id[o.frame_id].image_points), d])
            out["vectors"][o.frame_id] = {"camera": o.camera_id, "width": w, "height": h,
                                          "points": np.round(pts, 4).tolist()}
        out["per_frame"][o.frame_id] = {"camera": o.camera_id, "kind": o.kind, "rms_px": rms}
    out["per_camera"] = {cid: float(np.sqrt(np.mean(v))) for cid, v in squares.items()}
    write_atomic(cached, json.dumps(out).encode())
    return out
