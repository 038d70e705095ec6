"""A simulated capture: the frames a CPC run would take on a scenario's station, as a DATASET.md folder.

Per camera: the capture planner's turntable readings (true angles carry the turntable's
reading error, the recorded ones are what the encoder said) and free frames of a board held
at varied poses in front of the camera. The manifest's ``truth`` holds the scenario's result
document plus, per frame, the true readings and the camera's world-to-camera pose.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from simulators.render import Renderer
from simulators.scene import Scenario
from solver.dataset import (
    DATASET_FORMAT, DatasetWriter, Frame, Gauge, Manifest, TruthFrame, TurntableReading, encode_png, frame_file,
)
from solver.model import FrameObservation
from solver.frames import Mat3, Vec3, matrix_to_rotvec, pose_to_rvec_tvec, rotvec_to_matrix, rvec_tvec_to_pose
from solver.planning import order_for_travel, plan_camera

ARCSEC = 1.0 / 3600.0


@dataclass(frozen=True)
class PlannedFrame:
    """One frame to render: who takes it, where the camera truly is, and what is recorded."""

    frame: Frame
    C_k_w: Mat3
    r_wk_w: Vec3
    true_reading: tuple[float, float] | None


def free_board_poses(scenario: Scenario, camera_id: str, count: int, rng: np.random.Generator,
                     max_tries: int = 2000) -> list[tuple[Mat3, Vec3]]:
    """Poses (C_k^w, r_wk^w) of camera ``camera_id`` relative to a freely held board.

    The board is 300..600 mm away (``capture.free_distance_mm``), tilted up to
    ``capture.free_tilt_deg`` about a random axis in its plane, turned in-plane at random,
    and wholly in view with the capture margin. Raises RuntimeError if none can be found.
    """
    cam = scenario.camera(camera_id).pinhole
    settings = scenario.capture
    outline = scenario.board.outline_w()
    centre = outline.mean(axis=0)
    poses: list[tuple[Mat3, Vec3]] = []
    for _ in range(max_tries):
        if len(poses) == count:
            break
        distance = rng.uniform(*settings.free_distance_mm)
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(0.3, 1.0) * settings.free_tilt_deg)
        spin = rng.uniform(-np.pi, np.pi)
        # Board axes in camera coordinates: spin about the optic axis, then tilt about an in-plane axis.
        tilt_axis = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        R_w_cam = rotvec_to_matrix(tilt * tilt_axis) @ rotvec_to_matrix([0.0, 0.0, spin])
        aim = np.array([rng.uniform(-0.25, 0.25) * cam.width / cam.K[0, 0],
                        rng.uniform(-0.25, 0.25) * cam.height / cam.K[1, 1], 1.0])
        t = aim / np.linalg.norm(aim) * distance - R_w_cam @ centre
        # OpenCV world-to-camera: X_cam = R X_w + t with R = C_w^k = R_w_cam.
        C_k_w, r_wk_w = rvec_tvec_to_pose(matrix_to_rotvec(R_w_cam), t)
        if r_wk_w[2] >= 0:
            continue
        uv, front = cam.project_world(outline, C_k_w, r_wk_w)
        if front.all() and cam.inside(uv, settings.margin_px).all():
            poses.append((C_k_w, r_wk_w))
    if len(poses) < count:
        raise RuntimeError(f"found only {len(poses)} of {count} free board poses for camera {camera_id!r}")
    return poses


def plan_capture(scenario: Scenario, seed: int) -> list[PlannedFrame]:
    """All frames of a simulated CPC capture, in capture order.

    Turntable frames are ordered to keep travel short; the true angles are the recorded
    readings plus a Gaussian error of σ = the turntable's accuracy (8 arcsec on the paper's).
    """
    rng = np.random.default_rng(seed)
    geometry = scenario.geometry()
    tt = scenario.turntable
    sigma = tt.accuracy_arcsec * ARCSEC
    planned: list[PlannedFrame] = []
    for cam in scenario.cameras:
        plan = plan_camera(geometry, cam.id, scenario.capture.turntable_frames, scenario.capture.margin_px)
        for n, (main, aux) in enumerate(order_for_travel(plan.readings_deg), start=1):
            true = (main + rng.normal(0.0, sigma), aux + rng.normal(0.0, sigma))
            C_k_w, r_wk_w = scenario.camera_pose(cam.id, *true)
            fid = f"{cam.id}-tt-{n:02d}"
            frame = Frame(id=fid, camera=cam.id, file=frame_file(cam.id, fid), kind="turntable",
                          turntable_deg=TurntableReading(main=main, aux=aux))
            planned.append(PlannedFrame(frame, C_k_w, r_wk_w, true))
        for n, (C_k_w, r_wk_w) in enumerate(free_board_poses(scenario, cam.id, scenario.capture.free_frames, rng), 1):
            fid = f"{cam.id}-free-{n:02d}"
            frame = Frame(id=fid, camera=cam.id, file=frame_file(cam.id, fid), kind="free")
            planned.append(PlannedFrame(frame, C_k_w, r_wk_w, None))
    return planned


# --- rendering in worker processes -----------------------------------------------------

_worker_renderer: Renderer | None = None


def _init_worker(scenario_json: str) -> None:
    global _worker_renderer
    _worker_renderer = Renderer(Scenario.model_validate_json(scenario_json))


def _render_png(job: tuple[str, Mat3, Vec3, int]) -> bytes:
    camera_id, C_k_w, r_wk_w, seed = job
    assert _worker_renderer is not None
    return encode_png(_worker_renderer.render(camera_id, C_k_w, r_wk_w, np.random.default_rng(seed)))


def capture_manifest(scenario: Scenario, planned: list[PlannedFrame], seed: int) -> Manifest:
    """The manifest of a simulated capture, truth included, with the planned frames listed (no hashes)."""
    truth = scenario.truth_result().model_dump(mode="json", exclude_none=True)
    truth["frames"] = {}
    for p in planned:
        rvec, tvec = pose_to_rvec_tvec(p.C_k_w, p.r_wk_w)
        reading = None if p.true_reading is None else TurntableReading(main=p.true_reading[0], aux=p.true_reading[1])
        truth["frames"][p.frame.id] = TruthFrame(turntable_deg=reading, rvec=tuple(rvec), tvec_mm=tuple(tvec)).model_dump(
            mode="json", exclude_none=True)
    return Manifest(
        format=DATASET_FORMAT,
        station={"name": f"sim-{scenario.name}", "turntable_model": "sim-902E", "scenario": scenario.name,
                 "seed": seed},
        board=scenario.board.spec,
        cameras=scenario.camera_specs(),
        turntable=scenario.turntable_spec(),
        gauge=Gauge(mount_height_mm=scenario.turntable.mount_height_mm),
        frames=[p.frame for p in planned],
        truth=truth,
    )


def simulated_corners(scenario: Scenario, seed: int, noise_px: float | None = None
                      ) -> tuple[Manifest, list[FrameObservation]]:
    """A capture without images: the manifest (truth included) and every frame's board corners at
    the truth projection plus Gaussian noise of ``noise_px`` per coordinate (default: the
    scenario's corner noise). For Monte Carlo, where rendering each seed would cost minutes."""
    planned = plan_capture(scenario, seed)
    rng = np.random.default_rng(10_000 + seed)
    sigma = scenario.corner_noise_px if noise_px is None else noise_px
    obj = scenario.board.spec.object_points()
    observations = []
    for p in planned:
        uv, _ = scenario.camera(p.frame.camera).pinhole.project_world(obj, p.C_k_w, p.r_wk_w)
        reading = None if p.frame.turntable_deg is None else (p.frame.turntable_deg.main, p.frame.turntable_deg.aux)
        observations.append(FrameObservation(p.frame.id, p.frame.camera, p.frame.kind, reading, obj,
                                             uv + rng.normal(0.0, sigma, uv.shape)))
    return capture_manifest(scenario, planned, seed), observations


def write_capture(scenario: Scenario, out: str | os.PathLike[str], seed: int = 1, workers: int | None = None,
                  progress: Callable[[int, int], None] | None = None) -> Path:
    """Render scenario ``scenario``'s capture into folder ``out`` (DATASET.md, truth included).

    Rendering runs in ``workers`` processes (default: the machine's cores); ``progress``
    is called with (frames done, frames total). Returns the manifest's path.
    """
    planned = plan_capture(scenario, seed)
    manifest = capture_manifest(scenario, planned, seed).model_copy(update={"frames": []})
    writer = DatasetWriter(out, manifest)
    seeds = np.random.SeedSequence(seed).spawn(len(planned))
    jobs = [(p.frame.camera, p.C_k_w, p.r_wk_w, int(s.generate_state(1)[0])) for p, s in zip(planned, seeds)]
    n_workers = workers or os.cpu_count() or 1
    with ProcessPoolExecutor(max_workers=n_workers, initializer=_init_worker,
                             initargs=(scenario.model_dump_json(),)) as pool:
        for done, (p, png) in enumerate(zip(planned, pool.map(_render_png, jobs, chunksize=4)), start=1):
            writer.add_encoded(p.frame, png)
            if progress:
                progress(done, len(planned))
    return writer.finish()
