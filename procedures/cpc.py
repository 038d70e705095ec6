"""The CPC sequence (paper Figure 8 and Appendix A.3, made measurable), as engine steps.

preparation -> levelling -> laser alignment -> free-board frames -> turntable capture ->
solve -> verify -> report. Every frame is written, fsync'd and hashed, then recorded in the
run store, so a crash loses nothing and a resumed run continues from the last recorded frame.
A device fault pauses the run with the device's own reason. A step that cannot finish for want
of data (too few free frames, the board or the laser spot not found, the solver's refusal)
pauses the run with the reason and offers to redo it (engine.RedoOffered); nothing recorded
before is lost. Each step that needs a pose commands it and reads it back within
devices.pose_tolerance_deg before it measures, and records the pose it measured at.
Degrees and millimetres; frames per CONVENTIONS.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import errno
import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from drivers.accelerometer import SpecificForce, tilt
from drivers.errors import ConnectionLost, DeviceError, DeviceFault, DeviceTimeout, LimitError, ProtocolError
from drivers.station_file import StationFile
from procedures.commissioning import commissioning_warnings, plain
from procedures.devices import HOME_POSE_DEG, StationDevices, check_pose, go_home, go_to_pose
from procedures.engine import PauseRequested, RedoOffered, Step, StepContext, StepFailed
from procedures.guidance import (
    Coverage, fit_trace, frame_parameters, is_novel, is_still, laser_guidance, levelling_guidance,
    locate_spot_on_board, reprojection_errors,
)
from procedures.store import FrameRecord
from solver.camera import PinholeCamera
from solver.dataset import (
    DATASET_FORMAT, CameraSpec, DatasetError, Frame, Gauge, Manifest, TurntableReading, TurntableSpec, decode_png,
    encode_png, frame_file, load_dataset, to_json, write_atomic,
)
from solver.detection import detect_board
from solver.initial import ObservabilityError
from solver.intrinsics import CalibrationError
from solver.paper_method import PaperMethodError
from solver.exports import kalibr_camchain, kalibr_losses, opencv_yaml
from solver.model import FrameObservation
from solver.pipeline import solve_dataset
from solver.certificate import certificate_from_folder
from solver.uncertainty import write_covariance_beside
from solver.planning import board_view, order_for_travel, plan_camera

log = logging.getLogger(__name__)

MAX_ADJUSTMENTS = 12
LEVELLING_READINGS = 3
LASER_SWEEP_POINTS = 5
FREE_FRAMES = 10
VERIFY_PER_CAMERA = 1


# --- shared helpers -------------------------------------------------------------------------

def station_of(ctx: StepContext) -> StationFile:
    return ctx.devices.station


DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def disk_full_message(path: Path, exc: OSError) -> str:
    try:
        free = f"{shutil.disk_usage(path.parent if path.parent.exists() else path.anchor).free / 1e6:.1f} MB free"
    except OSError:
        free = "free space unknown"
    return (f"disk full: cannot write {path} ({exc.strerror or exc}; {free}); nothing was recorded for it. "
            "Free some space, then resume")


@contextlib.contextmanager
def disk_full_pauses(folder: Path):  # noqa: ANN201
    """A full disk while writing the run's documents in ``folder`` pauses the run with that reason
    (the step re-runs on resume)."""
    try:
        yield
    except OSError as exc:
        if exc.errno in DISK_FULL_ERRNOS:
            raise PauseRequested(disk_full_message(Path(exc.filename) if exc.filename else folder / "...", exc)) from exc
        raise


def save_frame(ctx: StepContext, frame_id: str, camera: str, kind: str, image: np.ndarray,
               reading: tuple[float, float] | None = None, **extra: Any) -> FrameRecord:
    """Write the frame's PNG (fsync'd, atomically), hash it, then record it in the run store.

    A full disk (or a file size limit) pauses the run with that reason: the half-written temporary
    file is removed by write_atomic and nothing is recorded, so a resume takes the frame again."""
    data = encode_png(image)
    rel = frame_file(camera, frame_id) if kind != "verify" else f"verify/{camera}/{frame_id}.png"
    path = ctx.folder / "dataset" / rel
    try:
        write_atomic(path, data)
    except OSError as exc:
        if exc.errno in DISK_FULL_ERRNOS:
            raise PauseRequested(disk_full_message(path, exc)) from exc
        raise
    record = FrameRecord(frame_id=frame_id, camera=camera, kind=kind, file=rel,
                         sha256=hashlib.sha256(data).hexdigest(),
                         reading_main_deg=None if reading is None else reading[0],
                         reading_aux_deg=None if reading is None else reading[1],
                         extra=extra)
    ctx.store.add_frame(ctx.run_id, record)
    ctx.emit("frame_captured", frame_id=frame_id, camera=camera, kind=kind,
             reading_deg=None if reading is None else {"main": reading[0], "aux": reading[1]})
    return record


def jsonable(obj: Any) -> Any:
    """A guidance result (dataclasses, tuples, numpy numbers) as plain JSON values for events and outputs."""
    if dataclasses.is_dataclass(obj):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def levelling_payload(g: Any) -> dict:
    return {**jsonable(g), "instruction": g.instruction, "turn_board_deg": list(g.turn_deg)}


def coverage_payload(c: Coverage) -> dict:
    return {"progress": jsonable(c.progress), "covered_fraction": float(c.covered_fraction),
            "coverage_map": c.coverage_map.astype(int).tolist(), "good_enough": bool(c.good_enough)}


async def guarded(what: str, coro):  # noqa: ANN001, ANN201
    """Run a device operation; a fault, a lost line or a garbled answer pauses the run with the
    device's own reason."""
    try:
        return await coro
    except (DeviceFault, ConnectionLost, DeviceTimeout, ProtocolError) as exc:
        raise PauseRequested(str(exc) if str(exc).startswith(f"{what}:") else f"{what}: {exc}") from exc


async def capture_frame(ctx: StepContext, camera_id: str):  # noqa: ANN201 - a drivers.cameras.base.Frame
    """One frame of ``camera_id``. A frame that does not come in time or comes incomplete is retried
    once (a dropped frame is retried once by the driver itself); then the step fails naming the
    camera. A lost link pauses the run, as any device's; any other camera error fails the step."""
    for attempt in (1, 2):
        try:
            return await ctx.devices.capture(camera_id)
        except (DeviceTimeout, ProtocolError) as exc:
            if attempt == 2:
                raise StepFailed(f"camera {camera_id}: {exc.text} (retried once)") from exc
            ctx.log.warning("camera %s: %s; retrying once", camera_id, exc)
            ctx.emit("warning", message=f"camera {camera_id}: {exc.text}; retrying once")
        except ConnectionLost as exc:
            raise PauseRequested(f"camera {camera_id}: {exc.text}") from exc
        except DeviceError as exc:
            raise StepFailed(f"camera {camera_id}: {exc.text}") from exc
    raise AssertionError("unreachable")


async def measure_force(devices: StationDevices) -> SpecificForce:
    """One accelerometer reading; a garbled exchange the driver could not resynchronise from (a
    ProtocolError: never a number) is asked once more before it pauses the run."""
    try:
        return await devices.measure()
    except ProtocolError as exc:
        log.warning("accelerometer: %s; asking once more", exc)
        return await devices.measure()


async def averaged_force(devices: StationDevices, n: int = LEVELLING_READINGS) -> SpecificForce:
    forces = [await measure_force(devices) for _ in range(n)]
    return SpecificForce(*np.mean([[f.ax, f.ay, f.az] for f in forces], axis=0).tolist())


def reference_camera(station: StationFile) -> str:
    """The camera that faces the board at the zero pose (camera Z in the paper), else the first planned."""
    geometry = station.geometry()
    for cid in station.cameras:
        if plan_camera(geometry, cid, 3).facing_deg == (0.0, 0.0):
            return cid
    return next(iter(station.cameras))


# --- the steps ------------------------------------------------------------------------------

class Preparation(Step):
    name, title, operator = "preparation", "Preparation", True

    async def run(self, ctx: StepContext) -> dict:
        station = station_of(ctx)
        found = await guarded("simulator", ctx.devices.reset_simulated_lab())
        if found:  # a simulated station starts each run from the scenario's lab
            ctx.emit("warning", message="the simulated lab was put back to the scenario's start: " + "; ".join(found))
        await ctx.operator(
            f"Fix the calibration board ({station.board.type}, {station.board.square_mm:g} mm squares) where the "
            "cameras see it as the body turns; mount the body on the turntable with its locating pins; take any "
            "hand-held board out of the cameras' views and put the accelerometer on the turntable's mounting "
            f"surface; check that the station file '{station.name}' names these devices. Confirm when ready.",
            kind="prepare_station")
        # Home first: the fast checks then judge each camera's view at the pose the capture starts from,
        # not wherever the last run left the table (a board cut by the image edge costs a search seconds).
        status = await guarded("turntable", go_home(ctx.devices))
        checks = await commissioning_warnings(ctx)  # the doctor's fast subset (procedures/commissioning.py)
        return {"identities": ctx.devices.identities, "homed": bool(status.homed),
                "pose_deg": [status.main_deg, status.aux_deg], "lab_reset": found, "checks": checks}


PLACEMENT_NOISE_SIGMAS = 5.0
"""Two accelerometer placements whose readings differ by less than this many of the readings' own
standard deviations (per axis) are taken as one placement: the sensor was not moved."""
MIN_FORCE_SIGMA = 1e-6
"""m/s², the floor of the estimated reading noise (a simulated sensor may be noiseless)."""


@dataclasses.dataclass(frozen=True)
class Placement:
    """The averaged specific force (m/s², sensor axes) of one accelerometer placement and the
    standard deviation of its single readings per axis."""

    force: SpecificForce
    sigma: tuple[float, float, float]

    @property
    def upside_down(self) -> bool:
        return self.force.az < 0.0


async def measure_placement(devices: StationDevices, n: int = LEVELLING_READINGS) -> Placement:
    forces = np.array([[f.ax, f.ay, f.az] for f in [await measure_force(devices) for _ in range(n)]])
    return Placement(SpecificForce(*forces.mean(axis=0).tolist()), tuple(forces.std(axis=0, ddof=1).tolist()))


def same_placement(a: Placement, b: Placement, n: int = LEVELLING_READINGS) -> bool:
    """True when ``b`` reads what ``a`` read within the noise of the two means (the sensor did not move).

    The noise of one reading is pooled over the three axes of both placements (12 degrees of
    freedom from 3 readings each, steadier than each axis's own); the difference of two means of
    ``n`` readings has sqrt(2/n) times that. A board already as level as the surface reads the same
    too: the prompt that asks again lets the technician accept it with a reason."""
    fa, fb = np.array([a.force.ax, a.force.ay, a.force.az]), np.array([b.force.ax, b.force.ay, b.force.az])
    single = max(float(np.sqrt(np.mean(np.square([*a.sigma, *b.sigma])))), MIN_FORCE_SIGMA)
    return bool(np.all(np.abs(fa - fb) <= PLACEMENT_NOISE_SIGMAS * single * np.sqrt(2.0 / n)))


UPSIDE_DOWN = ("the accelerometer reads gravity along its -Z: it is upside down. Place it with its Z axis "
               "up (its base on the surface)")


class Levelling(Step):
    name, title, operator = "levelling", "Levelling the board (f_tz = f_wz)", True

    async def run(self, ctx: StepContext) -> dict:
        station, dev = station_of(ctx), ctx.devices
        tolerance = station.tolerances.levelling_arcsec
        # The surface is only the reference at the zero pose: command it and read it back first.
        pose = await guarded("turntable", go_to_pose(dev, *HOME_POSE_DEG, "levelling pose"))
        ctx.emit("pose", pose_deg=list(pose), target_deg=list(HOME_POSE_DEG), purpose="levelling")

        async def at_pose() -> tuple[float, float]:
            """The table must not have left the levelling pose since (read back before each measurement)."""
            reading = await guarded("turntable", dev.turntable.read_position())
            try:
                return check_pose(dev, reading, HOME_POSE_DEG, "levelling pose")
            except DeviceFault as exc:
                raise PauseRequested(str(exc)) from exc

        request = ("Place the accelerometer on the turntable's mounting surface, its X axis along the turntable's X "
                   "axis. Confirm when it rests.")
        while True:
            await ctx.operator(request, kind="place_accelerometer_turntable")
            surface_pose = await at_pose()
            surface_reading = await guarded("accelerometer", measure_placement(dev))
            if not surface_reading.upside_down:
                break
            request = f"{UPSIDE_DOWN} on the turntable's mounting surface. Confirm when it rests."
            ctx.emit("warning", message=UPSIDE_DOWN)
        surface = tilt(surface_reading.force)
        request = ("Place the accelerometer on the back of the board, its X axis along the board's X axis (its "
                   "columns). Confirm when it rests.")
        placement_override = None
        while True:
            inputs = await ctx.operator(request, kind="place_accelerometer_board", schema=ACCEPT_SCHEMA)
            await at_pose()
            board_reading = await guarded("accelerometer", measure_placement(dev))
            if board_reading.upside_down:
                reason = UPSIDE_DOWN
            elif inputs.get("accept"):  # the technician says it was moved: the board is as level as the surface
                placement_override = str(inputs.get("reason") or "accepted without a reason")
                break
            elif same_placement(surface_reading, board_reading):
                reason = ("the accelerometer reads the same as on the turntable's surface, within its noise: it "
                          "has not been moved to the board")
            else:
                break
            ctx.emit("warning", message=reason)
            request = (f"{reason}. Place it on the back of the board, its X axis along the board's X axis, then "
                       "confirm; or, if it is on the board already, accept with a reason.")

        async def live() -> dict:
            return {**levelling_payload(levelling_guidance(surface, tilt(await averaged_force(dev, 1)), tolerance)),
                    "pose_deg": list(surface_pose)}

        override = None
        for iteration in range(1, MAX_ADJUSTMENTS + 1):
            await ctx.checkpoint()
            pose = await at_pose()
            g = levelling_guidance(surface, tilt(await guarded("accelerometer", averaged_force(dev))), tolerance)
            ctx.emit("guidance", step=self.name, **levelling_payload(g), pose_deg=list(pose))
            if g.within_tolerance:
                break
            override = await ask_adjustment(ctx, f"Level the board: {g.instruction}. Confirm when adjusted",
                                            guidance=live)
            if override is not None:
                break
        else:
            raise RedoOffered(f"the board is still {g.instruction} after {MAX_ADJUSTMENTS} adjustments")
        return {"surface_tilt_deg": [surface.about_x_deg, surface.about_y_deg], **levelling_payload(g),
                "iterations": iteration, "override": override, "placement_override": placement_override,
                "pose_deg": list(pose), "surface_pose_deg": list(surface_pose)}


ACCEPT_SCHEMA = {"type": "object", "properties": {"accept": {"type": "boolean"}, "reason": {"type": "string"}}}


async def ask_adjustment(ctx: StepContext, request: str, guidance=None) -> str | None:  # noqa: ANN001
    """Ask the technician to adjust the board (``request``), or to accept it as it is with a reason.
    Returns the override reason when accepted, None when the technician confirms an adjustment."""
    inputs = await ctx.operator(f"{request}, or accept it as it is with a reason.", guidance=guidance,
                                schema=ACCEPT_SCHEMA, kind="adjust_board")
    return str(inputs.get("reason") or "accepted without a reason") if inputs.get("accept") else None


class LaserAlignment(Step):
    name, title, operator = "laser_alignment", "Aligning the board's heading with the laser trace", True

    async def run(self, ctx: StepContext) -> dict:
        station, dev = station_of(ctx), ctx.devices
        ref = reference_camera(station)
        plan = plan_camera(station.geometry(), ref, 11, station.tolerances.capture_margin_px)
        auxes = sorted(a for m, a in plan.readings_deg if m == plan.facing_deg[0])
        sweep = [auxes[i] for i in np.round(np.linspace(0, len(auxes) - 1, LASER_SWEEP_POINTS)).astype(int)]
        cam = station.cameras[ref]
        pinhole = PinholeCamera.from_intrinsics(cam.nominal_intrinsics, cam.width, cam.height)
        override, g, points, used = None, None, [], []
        await guarded("turntable", dev.turntable.set_laser(True))
        try:
            for iteration in range(1, MAX_ADJUSTMENTS + 1):
                points, used, poses = [], [], []
                # a new sweep: what the last one showed no longer holds (the board was turned since)
                ctx.emit("sweep_started", sweep=iteration, aux_deg=list(sweep), main_deg=plan.facing_deg[0], camera=ref)
                for n, aux in enumerate(sweep):
                    await ctx.checkpoint()
                    pose = await guarded("turntable", go_to_pose(dev, plan.facing_deg[0], aux, f"laser sweep {n + 1}"))
                    frame = await capture_frame(ctx, ref)
                    det = detect_board(frame.image, station.board)
                    found = locate_spot_on_board(frame.image, det, station.board, pinhole.K, pinhole.dist) if det.ok else None
                    if found is not None:
                        points.append(found[1])
                        used.append(aux)
                        poses.append(list(pose))
                    ctx.progress(n + 1, len(sweep), f"laser sweep {iteration}: aux {aux:.2f}° "
                                                    f"(read main {pose[0]:.4f}°, aux {pose[1]:.4f}°)")
                if len(points) < 3:
                    raise RedoOffered(f"camera {ref} saw the laser spot on the board in {len(points)} of "
                                      f"{len(sweep)} sweep positions; check the laser and the exposure")
                g = laser_guidance(fit_trace(np.array(points), aux_deg=used), station.tolerances.laser_trace_deg)
                payload = {**jsonable(g), "instruction": g.instruction, "turn_board_deg": [0.0, 0.0, g.turn_about_z_deg],
                           "trace_mm": np.array(points).tolist(), "camera": ref, "sweep": iteration,
                           "pose_deg": poses}
                ctx.emit("guidance", step=self.name, **payload)
                if g.within_tolerance:
                    break
                override = await ask_adjustment(ctx, f"Align the board: {g.instruction}. Confirm when turned")
                if override is not None:
                    break
            else:
                raise RedoOffered(f"the laser trace is still off after {MAX_ADJUSTMENTS} adjustments")
        finally:  # the link may be what failed: never let this hide the pause (make_safe retries it)
            with contextlib.suppress(DeviceError):
                await dev.turntable.set_laser(False)
        return {**payload, "sweep_aux_deg": used, "sweep_pose_deg": poses, "iterations": iteration,
                "override": override}


MIN_FREE_FRAMES = 4
"""Zhang's method needs at least this many free frames of a camera; fewer are never accepted."""
OVERRIDE_SCHEMA = {"type": "object", "properties": {"override": {"type": "boolean"}, "reason": {"type": "string"}}}


def free_frames_target_met(frames: int, good_enough: bool) -> bool:
    """The coverage target: every coverage progress (x, y, size, skew) at 1, or FREE_FRAMES frames."""
    return good_enough or frames >= FREE_FRAMES


def free_frames_refusal(camera: str, frames: int, good_enough: bool, inputs: dict) -> str | None:
    """Why a confirm of camera ``camera``'s free frames is refused now, or None if it is accepted."""
    if frames < MIN_FREE_FRAMES:
        return (f"camera {camera}: {frames} free frame{'s' if frames != 1 else ''} taken; Zhang's method needs at "
                f"least {MIN_FREE_FRAMES}: hold the board at {MIN_FREE_FRAMES - frames} more new pose(s)")
    if free_frames_target_met(frames, good_enough):
        return None
    if inputs.get("override") and str(inputs.get("reason") or "").strip():
        return None
    return (f"camera {camera}: the coverage target is not met ({frames} of {FREE_FRAMES} frames and the coverage "
            "of position, size and skew not complete): take more frames, or confirm with "
            "{\"override\": true, \"reason\": \"...\"}")


def free_frames_requirements(camera: str, frames: int, coverage: Coverage) -> dict:
    """What the free-frames prompt requires, for the UI beside its confirm button."""
    met = free_frames_target_met(frames, coverage.good_enough)
    return {"camera": camera, "frames": frames, "min_frames": MIN_FREE_FRAMES, "target_frames": FREE_FRAMES,
            "coverage_good_enough": bool(coverage.good_enough), "target_met": met,
            "override_allowed": frames >= MIN_FREE_FRAMES and not met,
            "progress": jsonable(coverage.progress), "covered_fraction": float(coverage.covered_fraction)}


class FreeFrames(Step):
    name, title, operator = "free_frames", "Free-board frames for the intrinsics", True

    async def run(self, ctx: StepContext) -> dict:
        station, dev = station_of(ctx), ctx.devices
        out = {}
        for cid, cam in station.cameras.items():
            taken = [f for f in ctx.store.frames(ctx.run_id) if f.camera == cid and f.kind == "free"]
            coverage = Coverage(image_size=(cam.width, cam.height))
            previous_params = []
            for f in taken:  # a resumed run keeps what it had
                det = detect_board(load_png(ctx.folder / "dataset" / f.file), station.board)
                if det.ok:
                    p = frame_parameters(det, (cam.width, cam.height))
                    coverage.add(p, det.image_points)
                    previous_params.append(p)
            state = {"last": None, "count": len(taken)}

            async def work(cid: str = cid, cam=cam, coverage=coverage, previous_params=previous_params,  # noqa: ANN001
                           state=state) -> dict:
                if state["count"] < FREE_FRAMES:
                    frame = await dev.capture(cid)
                    det = detect_board(frame.image, station.board)
                    if det.ok:
                        params = frame_parameters(det, (cam.width, cam.height))
                        still = state["last"] is not None and is_still(state["last"], det.image_points)
                        state["last"] = det.image_points
                        if still and is_novel(params, previous_params):
                            state["count"] += 1
                            save_frame(ctx, f"{cid}-free-{state['count']:02d}", cid, "free", frame.image,
                                       frame_counter=frame.frame_counter)
                            coverage.add(params, det.image_points)
                            previous_params.append(params)
                    else:
                        state["last"] = None
                done = free_frames_target_met(state["count"], coverage.good_enough)
                refusal = free_frames_refusal(cid, state["count"], coverage.good_enough, {})
                return {"camera": cid, "frames": state["count"], "target": FREE_FRAMES, "done": done,
                        "min_frames": MIN_FREE_FRAMES, "confirm_allowed": refusal is None, "confirm_refusal": refusal,
                        "override_allowed": state["count"] >= MIN_FREE_FRAMES and not done,
                        **coverage_payload(coverage)}

            ctx.emit("guidance", step=self.name, camera=cid, frames=state["count"], target=FREE_FRAMES, done=False,
                     min_frames=MIN_FREE_FRAMES)
            inputs = await ctx.operator(
                f"Hold a board in front of camera {cid} at varied distances, positions and tilts; hold it still at "
                f"each pose: the station takes a frame when the board is still and in a new pose. Confirm when the "
                f"coverage is good (at least {MIN_FREE_FRAMES} frames; below the coverage target only with a reason).",
                guidance=work, interval_s=0.3, kind="hold_board", camera=cid, schema=OVERRIDE_SCHEMA,
                accept=lambda inputs, cid=cid, state=state, coverage=coverage: free_frames_refusal(
                    cid, state["count"], coverage.good_enough, inputs),
                requirements=lambda cid=cid, state=state, coverage=coverage: free_frames_requirements(
                    cid, state["count"], coverage))
            if state["count"] < MIN_FREE_FRAMES:  # the prompt refuses this; kept for a resumed or raced answer
                raise RedoOffered(f"camera {cid}: only {state['count']} free frames; Zhang's method needs at least "
                                  f"{MIN_FREE_FRAMES}")
            out[cid] = {"frames": state["count"], **coverage_payload(coverage),
                        "override": (str(inputs.get("reason")) if inputs.get("override") else None)}
        return out


def load_png(path: Path) -> np.ndarray:
    return decode_png(path.read_bytes())


TURNTABLE_FRAMES = 11
"""Per camera, as the paper's Section 4.2."""


def planned_turntable_frames(station: StationFile, per_camera: int = TURNTABLE_FRAMES) -> list[tuple[str, str, float, float]]:
    """(frame id, camera, main, aux) of every turntable frame, in the order that keeps travel short.
    Frame ids follow each camera's plan, so a resumed run finds the same ids."""
    geometry = station.geometry()
    frames = []
    for cid in station.cameras:
        plan = plan_camera(geometry, cid, per_camera, station.tolerances.capture_margin_px)
        frames += [(f"{cid}-tt-{n:02d}", cid, m, a) for n, (m, a) in enumerate(plan.readings_deg, start=1)]
    order = order_for_travel([(m, a) for _, _, m, a in frames],
                             speed_deg_s=(station.turntable.max_speed_deg_s,) * 2)
    by_reading: dict[tuple[float, float], list] = {}
    for f in frames:
        by_reading.setdefault((f[2], f[3]), []).append(f)
    return [by_reading[r].pop(0) for r in order]


def planner_station(station: StationFile, corner_noise_px: float = 0.1) -> "PlannerStation":
    """The station file as solver/info_planner.py sees it: nominal geometry, board corners, motion profile."""
    from solver.info_planner import MotionProfile, PlannerStation

    tt = station.turntable
    return PlannerStation(station.geometry(), station.board.object_points(),
                          MotionProfile(tt.max_speed_deg_s, tt.accel_deg_s2, tt.settle_s),
                          tt.accuracy_arcsec, corner_noise_px, station.tolerances.capture_margin_px)


_INFO_PLANS: dict[str, Any] = {}


def info_plan(station: StationFile, free_frames: bool = False):  # noqa: ANN201 - a solver.info_planner.InfoPlan
    """The information-based plan of this station (solver/info_planner.py), computed once per
    station file and process (a few seconds), so the capture, a resume and the verify step see one plan."""
    from solver.info_planner import plan_capture, prepare

    key = f"{free_frames}:{station.model_dump_json()}"
    if key not in _INFO_PLANS:
        _INFO_PLANS[key] = plan_capture(prepare(planner_station(station)), free_frames=free_frames)
    return _INFO_PLANS[key]


def hands_free(config: dict) -> bool:
    """The run config's ``free_frames = false``: no hand-held frames, the turntable poses from the information planner."""
    value = config.get("free_frames", True)
    if not isinstance(value, bool):
        raise StepFailed(f"run config: free_frames must be true or false, not {value!r}")
    return not value


def frames_per_camera(config: dict) -> int:
    """The run config's ``turntable_frames_per_camera`` (default 11), checked: StepFailed says what is wrong."""
    n = config.get("turntable_frames_per_camera", TURNTABLE_FRAMES)
    if isinstance(n, bool) or not isinstance(n, int) or not MIN_FRAMES_PER_CAMERA <= n <= MAX_FRAMES_PER_CAMERA:
        raise StepFailed(f"run config: turntable_frames_per_camera must be a whole number from {MIN_FRAMES_PER_CAMERA} "
                         f"to {MAX_FRAMES_PER_CAMERA}, not {n!r}")
    return n


MIN_FRAMES_PER_CAMERA, MAX_FRAMES_PER_CAMERA = 3, 100


def checked_plan(ctx: StepContext) -> list[tuple[str, str, float, float]]:
    """The planned turntable frames of this run, every target checked against the station's limits
    before anything moves: a run never starts a capture it would have to break off at a limit."""
    station = station_of(ctx)
    try:
        if hands_free(ctx.config):
            from solver.info_planner import capture_order
            planned = capture_order(info_plan(station))
        else:
            planned = planned_turntable_frames(station, frames_per_camera(ctx.config))
    except ValueError as exc:  # the planner: no pose within the limits shows a camera the whole board
        raise StepFailed(f"capture plan: {exc}") from exc
    limits = ctx.devices.limits
    for fid, _cid, main, aux in planned:
        try:
            limits.check(ctx.devices.turntable.name, main, aux, limits.max_speed_deg_s)
        except LimitError as exc:
            raise StepFailed(f"capture plan: frame {fid}: {exc.text}; check the station file's turntable limits") from exc
    return planned


class TurntableCapture(Step):
    name, title = "turntable_capture", "Turntable capture"

    async def run(self, ctx: StepContext) -> dict:
        station, dev = station_of(ctx), ctx.devices
        if hands_free(ctx.config):  # a few seconds of planning: off the event loop, then cached
            await asyncio.to_thread(info_plan, station)
        planned = checked_plan(ctx)
        bound = ([(p.worst_ratio, p.worst) for p in info_plan(station).poses if p.kind == "turntable"]
                 if hands_free(ctx.config) else None)
        done = {f.frame_id for f in ctx.store.frames(ctx.run_id)}
        retaken = []
        # A resumed run may find the table still moving (a crash mid-move) or without its reference:
        # go_home waits until it rests, homes it if needed and ends at the home pose.
        await guarded("turntable", go_home(dev))
        for n, (fid, cid, main, aux) in enumerate(planned, start=1):
            if fid in done:
                continue
            await ctx.checkpoint()
            ctx.emit("moving_to", frame_id=fid, camera=cid, main_deg=main, aux_deg=aux)
            reading = await guarded("turntable", go_to_pose(dev, main, aux, fid))
            for attempt in (1, 2):
                frame = await capture_frame(ctx, cid)
                det = detect_board(frame.image, station.board)
                if det.ok:
                    break
                if attempt == 1:
                    retaken.append(fid)
            else:
                raise RedoOffered(f"camera {cid}: {det.reason} at main {main:.3f}°, aux {aux:.3f}° (retaken once); "
                                  f"check that the board is mounted and lit, then redo the step (the "
                                  f"{sum(1 for f in ctx.store.frames(ctx.run_id) if f.kind == 'turntable')} turntable "
                                  "frames taken are kept)")
            save_frame(ctx, fid, cid, "turntable", frame.image, reading, frame_counter=frame.frame_counter,
                       planned_deg=[main, aux])
            ctx.progress(n, len(planned), f"{fid} at main {reading[0]:.4f}°, aux {reading[1]:.4f}°")
            if bound is not None:  # the information planner's bound once this frame is in: worst σ / target
                ctx.emit("predicted_sigma", frame_id=fid, worst_ratio=bound[n - 1][0], worst=bound[n - 1][1],
                         target_met=bound[n - 1][0] <= 1.0)
        out = {"frames": len(planned), "retaken": retaken, "plan": capture_plan_summary(ctx, planned)}
        if bound is not None:  # hands-free: the planner's bound for the captured plan, for the report
            plan = info_plan(station)
            out["predicted"] = plain({"sigma": plan.prediction.extrinsics(),  # non-finite values as None
                                      "projection_px": plan.prediction.projection_px,
                                      "worst_ratio": bound[-1][0] if bound else None, "met": plan.met,
                                      "shortfall": plan.shortfall,
                                      "target": plan.target_extrinsics(),
                                      "projection_target_px": plan.targets.projection_px,
                                      "worst": bound[-1][1] if bound else None})
        return out


def capture_plan_summary(ctx: StepContext, planned: list[tuple[str, str, float, float]]) -> dict:
    """The plan a run's capture followed, for the report: which planner, turntable frames (per
    camera), the hand-held frames taken, and the motion time of the planned moves from the zero
    pose (s: both axes at once on the station's trapezoid, the longer axis, plus settling)."""
    from solver.info_planner import MotionProfile

    tt = station_of(ctx).turntable
    per_camera: dict[str, int] = {}
    for _, cid, _, _ in planned:
        per_camera[cid] = per_camera.get(cid, 0) + 1
    motion = MotionProfile(tt.max_speed_deg_s, tt.accel_deg_s2, tt.settle_s)
    free = hands_free(ctx.config)
    return {"planner": "information (hands-free)" if free else "sweeps through the facing pose",
            "hands_free": free, "turntable_frames": len(planned), "per_camera": per_camera,
            "free_frames": sum(1 for f in ctx.store.frames(ctx.run_id) if f.kind == "free"),
            "motion_s": round(motion.sequence_time_s([(m, a) for _, _, m, a in planned]), 2)}


def write_manifest(ctx: StepContext, truth: dict | None) -> Path:
    """The run's capture folder per DATASET.md, from the frames in the store (truth added when simulated)."""
    station = station_of(ctx)
    frames = []
    for f in ctx.store.frames(ctx.run_id):
        if f.kind not in ("turntable", "free"):
            continue
        reading = None if f.reading_main_deg is None else TurntableReading(main=f.reading_main_deg, aux=f.reading_aux_deg)
        frames.append(Frame(id=f.frame_id, camera=f.camera, file=f.file, kind=f.kind, turntable_deg=reading,
                            sha256=f.sha256, timestamp=f.recorded_at.isoformat()))
    manifest = Manifest(
        format=DATASET_FORMAT, station={"name": station.name, "run": ctx.run_id},
        board=station.board,
        cameras=[CameraSpec(id=cid, width=c.width, height=c.height, nominal_euler_213_deg=list(c.nominal_euler_213_deg))
                 for cid, c in station.cameras.items()],
        turntable=TurntableSpec(kinematics=station.turntable.kinematics, accuracy_arcsec=station.turntable.accuracy_arcsec),
        gauge=Gauge(mount_height_mm=station.turntable.mount_height_mm),
        frames=frames, truth=truth)
    path = ctx.folder / "dataset" / "manifest.json"
    write_atomic(path, to_json(manifest))
    return path


async def simulated_truth(ctx: StepContext) -> dict | None:
    """DATASET.md's truth key from the simulator: its result document and each recorded frame's truth."""
    raw = await ctx.devices.simulator_truth()
    if raw is None:
        return None
    truth = dict(raw["result"])
    truth["frames"] = {}
    for f in ctx.store.frames(ctx.run_id):
        t = raw["captures"].get(f.camera, {}).get(str(f.extra.get("frame_counter")))
        if t is not None and f.kind in ("turntable", "free"):
            truth["frames"][f.frame_id] = {k: v for k, v in t.items() if k != "held_board" and v is not None}
    return truth


SOLVER_REFUSALS = (ObservabilityError, DatasetError, PaperMethodError, CalibrationError)
"""What the solver says when it will not calibrate; anything else is a bug and fails loudly."""


class Solve(Step):
    name, title = "solve", "Solve (method=joint, and method=paper for the record)"

    async def run(self, ctx: StepContext) -> dict:
        truth = await simulated_truth(ctx)
        with disk_full_pauses(ctx.folder):
            write_manifest(ctx, truth)
        dataset = load_dataset(ctx.folder / "dataset")
        try:  # in a worker thread, so pause, abort and the event stream stay live during the solve
            result = await asyncio.to_thread(solve_dataset, dataset, "joint",
                                             progress=lambda m: ctx.emit("log", message=m))
        except SOLVER_REFUSALS as exc:  # the data is short: redo this step or an earlier one that takes it
            raise RedoOffered(f"the solver refused: {exc}") from exc
        sizes = {c.id: (c.width, c.height) for c in dataset.manifest.cameras}
        with disk_full_pauses(ctx.folder):
            write_atomic(ctx.folder / "result.json", to_json(result))
            for cid, (w, h) in sizes.items():
                write_atomic(ctx.folder / f"camera-{cid}.yml", opencv_yaml(result, cid, w, h).encode())
            write_atomic(ctx.folder / "camchain.yaml", kalibr_camchain(result, sizes).encode())
            write_covariance_beside(ctx.folder, result, sizes)  # covariance.json (docs/FORMATS.md)
        export_warnings = {"camchain.yaml": kalibr_losses(result, sizes)}
        for message in export_warnings["camchain.yaml"]:
            ctx.emit("warning", message=message)
        paper_note = None
        try:  # the baseline is for the record: whatever it does, it cannot fail the run
            paper = await asyncio.to_thread(solve_dataset, dataset, "paper")
            write_atomic(ctx.folder / "result-paper.json", to_json(paper))
        except Exception as exc:  # noqa: BLE001
            paper_note = f"method=paper did not give a result: {type(exc).__name__}: {exc}"
            ctx.emit("warning", message=paper_note)
        return {"result": "result.json", "rms_px": result.residuals.rms_px, "paper": paper_note or "result-paper.json",
                "rejected_frames": result.rejected_frames, "warnings": result.warnings,
                "export_warnings": {k: v for k, v in export_warnings.items() if v}}


class Verify(Step):
    name, title = "verify", "Verify on held-back poses"

    async def run(self, ctx: StepContext) -> dict:
        from solver.dataset import load_result
        station, dev = station_of(ctx), ctx.devices
        result = load_result(ctx.folder / "result.json")
        planned = checked_plan(ctx)
        done = {f.frame_id: f for f in ctx.store.frames(ctx.run_id)}
        observations, readings = [], {}
        for cid in station.cameras:
            mine = sorted(p for p in planned if p[1] == cid)  # plan order: the main sweep comes first
            # Neighbours whose midpoint keeps the whole board in view (of one sweep, in today's plan).
            pairs = [(a, b) for a, b in zip(mine, mine[1:])
                     if board_view(station.geometry(), cid, (a[2] + b[2]) / 2, (a[3] + b[3]) / 2,
                                   station.tolerances.capture_margin_px).visible] or list(zip(mine, mine[1:]))
            for k in range(VERIFY_PER_CAMERA):
                a, b = pairs[k]
                fid = f"{cid}-verify-{k + 1:02d}"
                if fid not in done:  # recorded only once the board is found in it, so a redo takes it again
                    await ctx.checkpoint()
                    reading = await guarded("turntable", go_to_pose(dev, (a[2] + b[2]) / 2, (a[3] + b[3]) / 2, fid))
                    frame = await capture_frame(ctx, cid)
                    det = detect_board(frame.image, station.board)
                    if not det.ok:
                        raise RedoOffered(f"camera {cid}: {det.reason} in held-back frame {fid}")
                    done[fid] = save_frame(ctx, fid, cid, "verify", frame.image, reading)
                record = done[fid]
                det = detect_board(load_png(ctx.folder / "dataset" / record.file), station.board)
                if not det.ok:
                    raise StepFailed(f"camera {cid}: {det.reason} in the recorded held-back frame {fid}")
                reading = (record.reading_main_deg, record.reading_aux_deg)
                observations.append(FrameObservation(fid, cid, "turntable", reading, det.object_points, det.image_points))
                readings[fid] = reading
        errors = reprojection_errors(result, observations, readings, kinematics=station.turntable.kinematics)
        return {"held_back_rms_px": errors, "max_rms_px": max(errors.values())}


class Report(Step):
    name, title = "report", "Report"

    async def run(self, ctx: StepContext) -> dict:
        result = json.loads((ctx.folder / "result.json").read_text())
        summary = {cid: {"euler_213_deg": c["euler_213_deg"], "position_in_body_mm": c["position_in_body_mm"],
                         "sigma": {k: c["sigma"][k] for k in ("euler_213_deg", "rotation_body_deg", "position_in_body_mm")}}
                   for cid, c in result["cameras"].items()}
        lev, laser = ctx.outputs.get("levelling", {}), ctx.outputs.get("laser_alignment", {})
        solve = ctx.outputs.get("solve", {})
        preconditions = {  # where each precondition was measured, as read back (deg), and how it ended
            "levelling": {k: lev.get(k) for k in ("pose_deg", "surface_pose_deg", "tilt_arcsec", "within_tolerance",
                                                   "override", "placement_override")} if lev else None,
            "laser_alignment": {k: laser.get(k) for k in ("sweep_pose_deg", "within_tolerance", "override")}
            if laser else None,
        }
        write_atomic(ctx.folder / "report.html", certificate_from_folder(  # the printable certificate (docs/FORMATS.md)
            ctx.folder, run_id=ctx.run_id, station=station_of(ctx).model_dump(mode="json"),
            operator=ctx.store.get_run(ctx.run_id).requested_by, outputs=ctx.outputs).encode())
        return {"folder": str(ctx.folder), "dataset": "dataset/", "result": "result.json", "summary": summary,
                "verify": ctx.outputs.get("verify", {}), "preconditions": preconditions,
                "export_warnings": solve.get("export_warnings", {}),
                "predicted": ctx.outputs.get("turntable_capture", {}).get("predicted"),
                "plan": ctx.outputs.get("turntable_capture", {}).get("plan")}


def cpc_sequence(config: dict) -> list[Step]:
    """The full CPC sequence; ``config["skip"]`` may name steps to leave out (e.g. for a re-capture).
    With ``config["free_frames"] = False`` there are no hand-held frames and the turntable capture
    takes the information planner's poses (solver/info_planner.py). With ``config["navigation"]`` the paper's Section 5 check follows the report
    (procedures/navigation_step.py: navigating from the LED beacons over a full turn)."""
    from procedures.navigation_step import NavigationTurn  # it uses this module's device helpers

    steps = [Preparation(), Levelling(), LaserAlignment(), FreeFrames(), TurntableCapture(), Solve(), Verify(), Report()]
    if config.get("navigation") is not None:
        steps.append(NavigationTurn())
    skip = set(config.get("skip", []))
    if config.get("free_frames", True) is False:  # hands-free: the turntable poses come from the information planner
        skip.add("free_frames")
    return [s for s in steps if s.name not in skip]


__all__ = ["cpc_sequence", "planned_turntable_frames", "reference_camera", "info_plan", "planner_station"]
