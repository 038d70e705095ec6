"""Stations: their devices (status, live figures as SSE, jog, camera preview), their queue,
and the history of their calibrations (the drift of each parameter over time)."""

from __future__ import annotations

import asyncio
import json
from typing import TYPE_CHECKING, Any, AsyncIterator

import cv2
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response, StreamingResponse

from drivers.errors import DeviceError, DeviceFault, DeviceTimeout, LimitError
from drivers.sim_lab import SimulatedLab
from procedures.store import RunState
from service import auth
from service.auth import Caller
from service.errors import ERROR_RESPONSES, ApiError
from service.models import Health, JogRequest, QueueOrder, RunOut, SimulatorAction, StationOut, WhoAmI
from service.preview import preview_jpeg
from service.routes_runs import get_run, hub_of, run_folder, worker_of
from service.worker import DeviceUnavailable, StationBusy

if TYPE_CHECKING:  # pragma: no cover
    from service.worker import StationWorker

router = APIRouter(responses=ERROR_RESPONSES)
STATUS_INTERVAL_S = 0.5


@router.get("/health", response_model=Health, tags=["service"], summary="Is the service up (no token needed)")
def health(request: Request) -> Health:
    hub = hub_of(request)
    return Health(status="ok", schema_version=hub.store.schema_version(), stations=sorted(hub.workers))


@router.get("/whoami", response_model=WhoAmI, tags=["service"], summary="The token's holder and role")
def whoami(caller: Caller = Depends(auth.viewer)) -> WhoAmI:
    return WhoAmI(name=caller.name, role=caller.role.value)


def _station_out(w: "StationWorker", hub) -> StationOut:  # noqa: ANN001
    t = w.station.turntable
    queued = hub.store.list_runs(state=RunState.queued, station=w.name, limit=1000)
    interrupted = hub.store.list_runs(state=RunState.interrupted, station=w.name, limit=100)
    return StationOut(name=w.name, simulated=bool(w.station.simulator), cameras=list(w.station.cameras),
                      board=w.station.board.model_dump(mode="json"),
                      limits={"main_deg": list(t.main_limits_deg), "aux_deg": list(t.aux_limits_deg),
                              "max_speed_deg_s": t.max_speed_deg_s},
                      running_run=w.running_run, queued=len(queued), interrupted=[r.id for r in interrupted])


@router.get("/stations", response_model=list[StationOut], tags=["stations"])
def stations(request: Request, _: Caller = Depends(auth.viewer)) -> list[StationOut]:
    hub = hub_of(request)
    return [_station_out(w, hub) for w in hub.workers.values()]


@router.get("/stations/{station}", response_model=StationOut, tags=["stations"])
def station(station: str, request: Request, _: Caller = Depends(auth.viewer)) -> StationOut:
    hub = hub_of(request)
    return _station_out(worker_of(hub, station), hub)


@router.get("/stations/{station}/devices", tags=["stations"],
            summary="The devices' status: turntable position and flags, laser, accelerometer, identities")
def devices(station: str, request: Request, _: Caller = Depends(auth.viewer)) -> dict[str, Any]:
    w = worker_of(hub_of(request), station)
    w.want_devices()
    return w.snapshot


@router.get("/stations/{station}/events/stream", tags=["stations"], response_class=StreamingResponse,
            summary="The device status every 0.5 s (Server-Sent Events, event 'status')",
            responses={200: {"content": {"text/event-stream": {}}}})
async def station_stream(station: str, request: Request, _: Caller = Depends(auth.viewer)) -> StreamingResponse:
    w = worker_of(hub_of(request), station)

    async def stream() -> AsyncIterator[bytes]:
        yield b"retry: 2000\n\n"
        n = 0
        while not await request.is_disconnected():
            w.want_devices()
            n += 1
            yield f"id: {n}\nevent: status\ndata: {json.dumps(w.snapshot, default=str)}\n\n".encode()
            await asyncio.sleep(STATUS_INTERVAL_S)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})


async def _on_worker(request: Request, w: "StationWorker", fn, what: str):  # noqa: ANN001, ANN202
    timeout = hub_of(request).settings.device_timeout_s
    try:
        return await w.call(fn, timeout)
    except StationBusy as exc:
        raise ApiError(409, "conflict", str(exc)) from None
    except LimitError as exc:
        raise ApiError(422, "invalid", f"{what} refused before anything was sent: {exc}") from None
    except DeviceFault as exc:  # the device said no (not homed, e-stop latched, a fault): the person can act
        raise ApiError(409, "conflict", f"{what} refused by the device: {exc}") from None
    except DeviceTimeout as exc:
        raise ApiError(504, "timeout", f"{what}: {exc}") from None
    except (DeviceUnavailable, DeviceError) as exc:
        raise ApiError(503, "unavailable", f"{what}: {exc}") from None
    except TimeoutError as exc:
        raise ApiError(504, "timeout", f"{what}: {exc}") from None
    except (KeyError, AttributeError, OSError) as exc:  # a device closed under the request (a run ending)
        raise ApiError(503, "unavailable", f"{what}: the device was closed during the request "
                       f"({type(exc).__name__}: {exc}); ask again") from None


@router.post("/stations/{station}/jog", tags=["stations"], summary="Move the turntable (refused during a run)")
async def jog(station: str, body: JogRequest, request: Request, _: Caller = Depends(auth.technician)) -> dict:
    w = worker_of(hub_of(request), station)
    t = w.station.turntable
    for axis, value, (lo, hi) in (("main", body.main_deg, t.main_limits_deg), ("aux", body.aux_deg, t.aux_limits_deg)):
        if not lo <= value <= hi:
            raise ApiError(422, "invalid", f"{axis} axis target {value:g} deg is outside the station's limits "
                           f"[{lo:g}, {hi:g}] deg; nothing was sent")
    if body.speed_deg_s is not None and body.speed_deg_s > t.max_speed_deg_s:
        raise ApiError(422, "invalid", f"speed {body.speed_deg_s:g} deg/s is over the station's maximum "
                       f"{t.max_speed_deg_s:g} deg/s; nothing was sent")
    reached = await _on_worker(request, w, lambda: w.jog(body.main_deg, body.aux_deg, body.speed_deg_s), "jog")
    return {"station": station, "reached": reached}


@router.post("/stations/{station}/home", tags=["stations"], summary="Home both axes (refused during a run)")
async def home(station: str, request: Request, _: Caller = Depends(auth.technician)) -> dict:
    w = worker_of(hub_of(request), station)
    return {"station": station, "reached": await _on_worker(request, w, w.home, "home")}


@router.post("/stations/{station}/stop", tags=["stations"], summary="Stop the turntable now (also during a run)")
async def stop(station: str, request: Request, _: Caller = Depends(auth.technician)) -> dict:
    w = worker_of(hub_of(request), station)
    await _on_worker(request, w, w.stop_table, "stop")
    return {"station": station, "stopped": True, "done": True}


@router.post("/stations/{station}/reset-fault", tags=["stations"],
             summary="Clear a latched fault or emergency stop once its cause is gone (refused during a run)")
async def reset_fault(station: str, request: Request, _: Caller = Depends(auth.technician)) -> dict:
    w = worker_of(hub_of(request), station)
    return {"station": station, "status": await _on_worker(request, w, w.reset_fault, "reset fault")}


@router.post("/stations/{station}/simulator", tags=["stations"],
             summary="A simulated station only: what the technician's hands would do (place the accelerometer, "
                     "turn the board or the laser, hold a board in front of a camera, put it down, take the fixed "
                     "board down or put it back)")
async def simulator_action(station: str, body: SimulatorAction, request: Request,
                           _: Caller = Depends(auth.technician)) -> dict:
    w = worker_of(hub_of(request), station)
    if not w.station.simulator:
        raise ApiError(409, "conflict", f"station {station} is a real station: do this by hand")
    lab = SimulatedLab(w.station.simulator)
    a = body.action
    if a in ("hold_board", "put_board_down") and body.camera not in w.station.cameras:
        raise ApiError(422, "invalid", f"{a} names a camera of the station: one of {list(w.station.cameras)}")
    if a in ("turn_board", "turn_laser"):
        if body.rotation_deg is None or max(abs(v) for v in body.rotation_deg) > 10:
            raise ApiError(422, "invalid", f"{a} needs rotation_deg, three angles of at most 10 deg")
    if a == "place_accelerometer" and body.on is None:
        raise ApiError(422, "invalid", "place_accelerometer needs 'on': turntable, board or none")
    calls = {"place_accelerometer": lambda: lab.place_accelerometer(body.on),
             "turn_board": lambda: lab.turn_board(body.rotation_deg), "turn_laser": lambda: lab.turn_laser(body.rotation_deg),
             "hold_board": lambda: lab.hold_board(body.camera), "put_board_down": lambda: lab.put_board_down(body.camera),
             "remove_board": lambda: lab.mount_board(False), "mount_board": lambda: lab.mount_board(True)}
    try:
        state = await asyncio.to_thread(calls[a])
    except DeviceError as exc:
        raise ApiError(503, "unavailable", str(exc)) from None
    return {"station": station, "action": a, "state": state}


@router.get("/stations/{station}/cameras/{camera}/preview.jpg", tags=["stations"], response_class=Response,
            summary="A frame as JPEG, with the detected board corners drawn when asked; X-Preview-Source: live "
                    "(grabbed now, also inside a run) or last (the camera's latest frame while a run opens or "
                    "closes its devices); 503 with the reason when there is none",
            responses={200: {"content": {"image/jpeg": {}}}})
async def preview(station: str, camera: str, request: Request, corners: bool = False,
                  width: int = Query(640, ge=64, le=4096), _: Caller = Depends(auth.technician)) -> Response:
    w = worker_of(hub_of(request), station)
    if camera not in w.station.cameras:
        raise ApiError(404, "not_found", f"station {station} has no camera {camera!r}; it has {list(w.station.cameras)}")

    async def make() -> tuple:
        frame, source = await _on_worker(request, w, lambda: w.preview(camera), f"camera {camera}")
        try:
            jpeg, found = await asyncio.to_thread(preview_jpeg, frame.image, w.station.board if corners else None, width)
        except (ValueError, TypeError, cv2.error) as exc:  # a frame that cannot be shown: said, never a 500
            raise ApiError(503, "unavailable", f"camera {camera}: the frame cannot be shown ({type(exc).__name__}: "
                           f"{exc}); ask again") from None
        return frame, source, jpeg, found

    frame, source, jpeg, found = await _one_at_a_time(request, (station, camera, corners, width), make)
    headers = {"Cache-Control": "no-store", "X-Frame-Counter": str(frame.frame_counter), "X-Preview-Source": source}
    if corners:
        headers["X-Corners-Found"] = str(found)
    return Response(jpeg, media_type="image/jpeg", headers=headers)


async def _one_at_a_time(request: Request, key: tuple, make):  # noqa: ANN001, ANN202
    """``make()``'s outcome, made once for every request of ``key`` that arrives while it is being made.

    A live view asks again when a frame is late (the UI gives up after 10 s); without this, each
    request it gave up on still took a frame and ran a board search in the service's thread pool,
    so on a loaded machine they piled up and starved every other action (a simulator action waited
    over 120 s behind them in the browser tests). Now the work of a key is bounded to one at a time,
    and a client that leaves does not cancel it for the others (``shield``)."""
    tasks: dict[tuple, asyncio.Task] = request.app.state.preview_tasks
    task = tasks.get(key)
    if task is None:
        task = tasks[key] = asyncio.ensure_future(make())

        def done(t: asyncio.Task) -> None:
            if tasks.get(key) is t:
                del tasks[key]
            if not t.cancelled():
                t.exception()  # retrieved, so an outcome nobody waits for any more is not logged as lost

        task.add_done_callback(done)
    return await asyncio.shield(task)


@router.get("/stations/{station}/queue", response_model=list[RunOut], tags=["stations"],
            summary="The queued runs of the station, in the order they will run")
def queue(station: str, request: Request, _: Caller = Depends(auth.viewer)) -> list[RunOut]:
    hub = hub_of(request)
    worker_of(hub, station)
    runs = hub.store.list_runs(state=RunState.queued, station=station, limit=1000)
    return [RunOut.of(r) for r in sorted(runs, key=lambda r: r.queue_position or 0)]


@router.put("/stations/{station}/queue", response_model=list[RunOut], tags=["stations"],
            summary="Reorder the queue: name every queued run once, in the new order")
def reorder(station: str, body: QueueOrder, request: Request, _: Caller = Depends(auth.scheduler)) -> list[RunOut]:
    hub = hub_of(request)
    w = worker_of(hub, station)
    try:
        runs = hub.store.reorder_queue(station, body.order)
    except ValueError as exc:
        raise ApiError(409, "conflict", str(exc)) from None
    w.wake()
    return [RunOut.of(r) for r in runs]


@router.get("/stations/{station}/history", tags=["stations"],
            summary="Finished calibrations of the station's body, oldest first, with 1-sigma")
def history(station: str, request: Request, limit: int = Query(100, ge=1, le=1000),
            _: Caller = Depends(auth.viewer)) -> list[dict[str, Any]]:
    hub = hub_of(request)
    worker_of(hub, station)
    out = []
    for record in reversed(hub.store.list_runs(state=RunState.done, station=station, limit=limit)):
        path = run_folder(hub, record) / "result.json"
        try:
            result = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        cams = {cid: {"euler_213_deg": c["euler_213_deg"], "position_in_body_mm": c["position_in_body_mm"],
                      "fx": c["intrinsics"]["fx"], "fy": c["intrinsics"]["fy"], "cx": c["intrinsics"]["cx"],
                      "cy": c["intrinsics"]["cy"], "sigma": c.get("sigma")}
                for cid, c in result.get("cameras", {}).items()}
        out.append({"run_id": record.id, "finished": record.updated.isoformat(), "cameras": cams,
                    "rms_px": (result.get("residuals") or {}).get("rms_px")})
    return out


__all__ = ["router", "get_run"]
