"""The simulated station's local HTTP API: its cameras, and the simulator-only controls.

Cameras (the contract drivers/cameras/sim_backend.py speaks):
    GET  /cameras/{id}               -> info JSON
    POST /cameras/{id}/capture       -> image/png with X-Frame-Counter, X-Timestamp, X-Exposure-Us;
                                        504 when a frame stalls past its timeout, 503 when one is dropped
    GET  /cameras/{id}/temperature   -> {"celsius": ...}
    PUT  /cameras/{id}/nodes         -> write the camera's stream-channel nodes ({"GevSCPSPacketSize": 9000, ...};
                                        the info JSON's "nodes" shows them), as a vendor's tool would
Simulator-only (what a technician's hands or a fault would do; never used by drivers):
    GET  /state                      -> board placement, true turntable angles, laser, accelerometer
    GET  /turntable/log              -> what the controller saw: every target written (refused or not),
                                        every move asked, every position served, commands, connections
    GET  /truth                      -> the truth as a result document, and each capture's true angles and pose
    POST /board/turn                 -> turn the fixed board by a small rotation
    POST /board/mount                -> take the fixed board down ({"mounted": false}) or put it back
    POST /laser/turn                 -> turn the laser's mount
    POST /accelerometer/place        -> put the accelerometer on the turntable, the board, or away
    POST /lab/reset                  -> the lab as the scenario starts (no board held, accelerometer on the
                                        turntable, board mounted; {"placement": true} also the board's
                                        placement): {"found": [what was otherwise, in words], "state": ...}
    POST /held-board/{id}            -> hold a board in front of camera {id} (rvec, tvec_mm); DELETE releases
    POST /held-board/{id}/next       -> hold it at the next of a set of varied poses (free frames)
    POST /faults                     -> inject a fault (see FaultRequest); when="mid_move" arms a turntable
                                        fault for halfway through the next accepted move
Served on 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Response
from pydantic import BaseModel, Field

from simulators.capture import free_board_poses
from solver.frames import matrix_to_euler213, pose_to_rvec_tvec

if TYPE_CHECKING:  # pragma: no cover
    from simulators.station import SimulatedStation


class CaptureRequest(BaseModel):
    exposure_us: float | None = Field(default=None, gt=0, le=10_000_000)
    gain_db: float | None = Field(default=None, ge=-48, le=48)
    timeout_s: float = Field(default=2.0, gt=0, le=3600)


class Rotation(BaseModel):
    rotation_deg: tuple[float, float, float]
    about: Literal["board", "turntable"] = "board"


class BoardMount(BaseModel):
    mounted: bool


class LaserTurn(BaseModel):
    rotation_deg: tuple[float, float, float]


class Placement(BaseModel):
    on: Literal["turntable", "board", "none"]


class LabReset(BaseModel):
    placement: bool = False


class HeldBoardPose(BaseModel):
    rvec: tuple[float, float, float]
    tvec_mm: tuple[float, float, float]


class FaultRequest(BaseModel):
    fault: Literal[
        "modbus_drop", "modbus_exception", "modbus_silent", "modbus_ok", "estop", "following_error", "drive_fault",
        "serial_garble", "serial_silence", "serial_error", "camera_drop", "camera_stall",
        "turntable_model_id", "encoder_stuck", "camera_saturate", "camera_ok", "serial_ok",
    ]
    camera: str | None = None
    count: int = Field(default=1, ge=1, le=100)
    code: int | None = Field(default=None, ge=1, le=255)
    when: Literal["now", "mid_move"] = "now"


def create_app(station: "SimulatedStation") -> FastAPI:
    app = FastAPI(title="MFNS simulated station (simulator-only API)", docs_url="/docs")

    def camera_or_404(camera_id: str):  # noqa: ANN202
        if camera_id not in station.scenario.camera_ids:
            raise HTTPException(404, f"no camera {camera_id!r}; this station has {station.scenario.camera_ids}")
        return station.scenario.camera(camera_id)

    @app.get("/cameras/{camera_id}")
    def camera_info(camera_id: str) -> dict:
        cam = camera_or_404(camera_id)
        return {"id": cam.id, "serial": station.camera_serial(cam.id), "vendor": "MFNS simulator",
                "model": "SimCam-1310", "width": cam.width, "height": cam.height,
                "pixel_formats": ["Mono8"] if station.scenario.render.bit_depth == 8 else ["Mono16"],
                "features": {"exposure": True, "gain": True, "pixel_format": False, "software_trigger": True,
                             "temperature": True, "frame_counter": True},
                "nodes": dict(station.camera_nodes[cam.id])}

    @app.put("/cameras/{camera_id}/nodes")
    def write_nodes(camera_id: str, nodes: dict[str, float]) -> dict:
        camera_or_404(camera_id)
        unknown = sorted(set(nodes) - set(station.CAMERA_NODE_NAMES))
        if unknown:
            raise HTTPException(422, f"no node {', '.join(unknown)}; writable: {', '.join(station.CAMERA_NODE_NAMES)}")
        if any(v < 0 for v in nodes.values()):
            raise HTTPException(422, "node values are never negative")
        current = station.camera_nodes[camera_id]
        current.update({k: (float(v) if k == "AcquisitionFrameRate" else int(v)) for k, v in nodes.items()})
        return dict(current)

    next_frame_at: dict[str, float] = {}

    async def frame_slot(camera_id: str) -> None:
        """Wait for the camera's next frame slot: like a real camera it delivers at most its
        AcquisitionFrameRate, however fast its frames are rendered (a still scene costs little)."""
        rate = station.camera_nodes[camera_id].get("AcquisitionFrameRate") or 0.0
        now = asyncio.get_running_loop().time()
        slot = max(now, next_frame_at.get(camera_id, now))
        next_frame_at[camera_id] = slot + (1.0 / rate if rate > 0 else 0.0)
        if slot > now:
            await asyncio.sleep(slot - now)

    @app.post("/cameras/{camera_id}/capture")
    async def capture(camera_id: str, request: CaptureRequest) -> Response:
        camera_or_404(camera_id)
        outcome = station.camera_fault(camera_id)
        if outcome == "drop":
            raise HTTPException(503, f"camera {camera_id}: frame dropped")
        if outcome == "stall":
            await asyncio.sleep(request.timeout_s)
            raise HTTPException(504, f"camera {camera_id}: no frame within {request.timeout_s} s")
        await frame_slot(camera_id)
        shot = await asyncio.to_thread(station.capture, camera_id, request.exposure_us, request.gain_db)
        return Response(shot.png, media_type="image/png", headers={
            "X-Frame-Counter": str(shot.counter), "X-Timestamp": f"{shot.timestamp_s:.6f}",
            "X-Exposure-Us": f"{shot.exposure_us:.1f}"})

    @app.get("/cameras/{camera_id}/temperature")
    def temperature(camera_id: str) -> dict:
        camera_or_404(camera_id)
        return {"celsius": station.camera_temperature(camera_id)}

    @app.get("/state")
    def state() -> dict:
        C_t_w, r_wt_w = station.lab.board_placement()
        main, aux = station.true_angles()
        return {"scenario": station.scenario.name,
                "board": {"euler_213_deg": matrix_to_euler213(C_t_w).tolist(), "r_wt_w_mm": r_wt_w.tolist()},
                "turntable_true_deg": {"main": main, "aux": aux},
                "laser_on": station.laser_on(),
                "laser_direction_b": station.lab.laser_direction_b.tolist(),
                "accelerometer_on": station.lab.accelerometer_on,
                "held_boards": sorted(station.lab.held),
                "board_mounted": station.lab.board_mounted}

    @app.get("/turntable/log")
    def turntable_log() -> dict:
        return station.turntable_server.log()

    @app.get("/truth")
    def truth() -> dict:
        """The station's truth now (result document) and, per camera and frame counter, each capture's truth."""
        return {"result": station.truth_result(),
                "captures": {cam: {str(n): t for n, t in log.items()} for cam, log in station.capture_truth.items()}}

    @app.post("/board/turn")
    def turn_board(r: Rotation) -> dict:
        station.lab.turn_board(r.rotation_deg, r.about)
        return state()

    @app.post("/board/mount")
    def mount_board(m: BoardMount) -> dict:
        station.lab.mount_board(m.mounted)
        return state()

    @app.post("/laser/turn")
    def turn_laser(r: LaserTurn) -> dict:
        station.lab.turn_laser(r.rotation_deg)
        return state()

    @app.post("/accelerometer/place")
    def place(p: Placement) -> dict:
        station.lab.place_accelerometer(p.on)
        return state()

    @app.post("/lab/reset")
    def reset_lab(r: LabReset | None = None) -> dict:
        found = station.lab.reset_for_run(placement=bool(r and r.placement))
        return {"found": found, "state": state()}

    @app.post("/held-board/{camera_id}")
    def hold(camera_id: str, pose: HeldBoardPose) -> dict:
        camera_or_404(camera_id)
        station.lab.hold_board(camera_id, pose.rvec, pose.tvec_mm)
        return state()

    next_poses: dict[str, list] = {}
    rng = np.random.default_rng(7919)  # the same sequence of poses at every start

    @app.post("/held-board/{camera_id}/next")
    def hold_next(camera_id: str) -> dict:
        """Hold the board at the next of a set of varied poses in front of camera {id} (what a
        technician's hands do for free frames; the set is drawn again when used up)."""
        camera_or_404(camera_id)
        if not next_poses.get(camera_id):
            next_poses[camera_id] = free_board_poses(station.scenario, camera_id, 40, rng)
        rvec, tvec = pose_to_rvec_tvec(*next_poses[camera_id].pop(0))
        station.lab.hold_board(camera_id, rvec.tolist(), tvec.tolist())
        return state()

    @app.delete("/held-board/{camera_id}")
    def release(camera_id: str) -> dict:
        camera_or_404(camera_id)
        station.lab.release_board(camera_id)
        return state()

    @app.post("/faults")
    async def fault(f: FaultRequest) -> dict:
        if f.fault.startswith("camera_"):
            if f.camera is None:
                raise HTTPException(422, "a camera fault names the camera")
            camera_or_404(f.camera)
        try:
            await station.inject_fault(f.fault, camera=f.camera, count=f.count, code=f.code, when=f.when)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        return {"injected": f.fault, "when": f.when}

    return app
