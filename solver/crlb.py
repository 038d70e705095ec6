"""The Cramér-Rao bound of the joint problem: the smallest 1σ any unbiased estimator can reach.

Evaluated at a simulated dataset's truth, for the frames it holds and a given corner noise
(px, per coordinate), with the turntable readings as measurements under their stated
accuracy. Same model as the joint estimator (solver/model.py), so the two compare directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.dataset import Dataset
from solver.joint import SparseJacobian, column_groups, finite_difference_steps
from solver.model import ARCSEC, FrameObservation, ModelOptions, ParameterLayout


@dataclass
class CramerRao:
    layout: ParameterLayout
    sigma: np.ndarray
    """1σ bound of every parameter, in the layout's units (rad for rotations, mm, px, arcsec)."""
    covariance: np.ndarray

    def camera_bounds(self, camera_id: str) -> dict[str, np.ndarray]:
        k = self.layout.camera_ids.index(camera_id)
        o = self.layout.camera_offset(k)
        s = self.sigma
        return {"intrinsics": s[o:o + 9], "rotation_body_deg": np.degrees(s[o + 9:o + 12]),
                "position_in_body_mm": s[o + 12:o + 15]}

    def turntable_bounds(self) -> dict[str, np.ndarray]:
        o = self.layout.o_turntable
        return {"rotation_deg": np.degrees(self.sigma[o:o + 3]), "origin_in_world_mm": self.sigma[o + 3:o + 6]}


def truth_layout(dataset: Dataset, observations: list[FrameObservation] | None = None) -> tuple[ParameterLayout, np.ndarray]:
    """The joint model's layout and parameter vector at the dataset's truth.

    Without ``observations`` every board corner of every frame counts as observed.
    """
    m = dataset.manifest
    truth = dataset.truth_result()
    if truth is None:
        raise ValueError(f"{dataset.root}: no truth in the manifest; the bound is evaluated at a simulated station's truth")
    frames_truth = dataset.truth_frames()
    if observations is None:
        obj = m.board.object_points()
        observations = []
        for f in m.frames:
            reading = None if f.turntable_deg is None else (f.turntable_deg.main, f.turntable_deg.aux)
            observations.append(FrameObservation(f.id, f.camera, f.kind, reading, obj, np.zeros((len(obj), 2))))
    camera_ids = sorted(c.id for c in m.cameras)
    layout = ParameterLayout(
        camera_ids=camera_ids, frames=observations, gauge=m.gauge,
        options=ModelOptions(kinematics=m.turntable.kinematics, reading_sigma_arcsec=max(m.turntable.accuracy_arcsec, 1e-3)),
        C_k_b0={c: np.asarray(truth.cameras[c].rotation_cam_to_body) for c in camera_ids},
        C_t_w0=np.asarray(truth.turntable.rotation_tt_to_world))
    x = np.zeros(layout.size)
    for k, c in enumerate(camera_ids):
        i = truth.cameras[c].intrinsics
        o = layout.camera_offset(k)
        x[o:o + 9] = [i.fx, i.fy, i.cx, i.cy, *i.dist]
        x[o + 12:o + 15] = truth.cameras[c].position_in_body_mm
    x[layout.o_turntable + 3:layout.o_turntable + 6] = truth.turntable.origin_in_world_mm
    for n, idx in enumerate(layout.tt_frames):
        f = layout.frames[idx]
        true = frames_truth[f.frame_id].turntable_deg
        x[layout.o_readings + 2 * n:layout.o_readings + 2 * n + 2] = (
            np.radians([true.main - f.reading_deg[0], true.aux - f.reading_deg[1]]) / ARCSEC)
    for n, idx in enumerate(layout.free_frames):
        t = frames_truth[layout.frames[idx].frame_id]
        x[layout.o_free + 6 * n:layout.o_free + 6 * n + 6] = np.r_[t.rvec, t.tvec_mm]
    return layout, x


def cramer_rao(dataset: Dataset, corner_noise_px: float = 0.1,
               observations: list[FrameObservation] | None = None) -> CramerRao:
    """The bound at the dataset's truth for corners of 1σ ``corner_noise_px`` per coordinate."""
    if corner_noise_px <= 0:
        raise ValueError("corner noise must be positive (px, 1σ per coordinate)")
    layout, x = truth_layout(dataset, observations)
    fun = lambda p: layout.residuals(p, corner_noise_px)  # noqa: E731
    J = SparseJacobian(fun, layout.sparsity(), column_groups(layout), lambda p: finite_difference_steps(layout, p))(x)
    Jd = J.toarray()
    norms = np.linalg.norm(Jd, axis=0)
    norms[norms == 0] = 1.0
    cov = np.linalg.inv((Jd / norms).T @ (Jd / norms)) / np.outer(norms, norms)
    return CramerRao(layout=layout, sigma=np.sqrt(np.clip(np.diag(cov), 0, None)), covariance=cov)


__all__ = ["CramerRao", "cramer_rao", "truth_layout"]
