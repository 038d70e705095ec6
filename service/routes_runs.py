"""Runs: create (queue or schedule), list, detail, steps, frames, events (JSON and SSE), the
result and its exports, the run folder as a zip, and the actions pause, resume, abort, redo, confirm."""

from __future__ import annotations

import asyncio
import json
import tempfile
import zipfile
from datetime import timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, AsyncIterator

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import FileResponse, Response, StreamingResponse

from solver.dataset import DatasetError, load_result
from solver.exports import kalibr_losses
from procedures.store import ACTIVE, TERMINAL, EventRecord, FrameRecord, RunNotFound, RunRecord, RunState, StepRecord
from service import auth
from service.auth import Caller
from service.errors import ERROR_RESPONSES, ApiError
from procedures.navigation_step import DEFAULT_HEADINGS
from service.residuals import run_residuals
from procedures.engine import ConfirmRefused, ends_run
from service.models import Accepted, ConfirmRequest, PromptOut, RedoRequest, RunCreate, RunDetail, RunOut
from service.settings import Role

from service.worker import StationBusy, StationWorker

if TYPE_CHECKING:  # pragma: no cover
    from service.app import Hub

router = APIRouter(tags=["runs"], responses=ERROR_RESPONSES)

#: files of a run folder that may be downloaded one by one (anything else: the zip)
RESULT_FILES = ("result.json", "result-paper.json", "covariance.json", "report.html", "camchain.yaml", "run.log")
SSE_KEEPALIVE_S = 15.0
#: how often a quiet stream looks whether its client is still there (and its subscription still needed)
SSE_POLL_S = 1.0
#: stored events replayed per read when a stream starts or catches up
SSE_REPLAY_PAGE = 200
MAX_SEQ = 2**53  # event sequence numbers are SQLite integers; larger ones cannot name an event


def hub_of(request: Request) -> "Hub":
    return request.app.state.hub


def shown(text: str, limit: int = 80) -> str:
    """``text`` quoted for a message, cut to ``limit`` characters: an error never echoes a huge input."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


def get_run(hub: "Hub", run_id: str) -> RunRecord:
    try:
        return hub.store.get_run(run_id)
    except RunNotFound:
        raise ApiError(404, "not_found", f"no run {shown(run_id)}; GET /api/runs lists the runs") from None


def worker_of(hub: "Hub", station: str) -> "StationWorker":
    w = hub.workers.get(station)
    if w is None:
        raise ApiError(404, "not_found", f"no station {shown(station)} in this service; it has {sorted(hub.workers)}")
    return w


def run_folder(hub: "Hub", record: RunRecord) -> Path:
    """The run's folder, also for a run of a station this service no longer drives."""
    worker = hub.workers.get(record.station)
    if worker is not None:
        return worker.engine.folder_of(record)
    named = (record.config or {}).get("folder")
    return Path(named) if named else hub.settings.runs_root / record.id


def result_files(hub: "Hub", record: RunRecord) -> list[str]:
    folder = run_folder(hub, record)
    if not folder.is_dir():
        return []
    names = [n for n in RESULT_FILES if _plain_file(folder / n)]
    return names + sorted(p.name for p in folder.glob("camera-*.yml") if _plain_file(p))


def _plain_file(path: Path) -> bool:
    """A regular file itself, not a link to one (a link planted in a run folder could point anywhere)."""
    return path.is_file() and not path.is_symlink()


def export_warnings(hub: "Hub", record: RunRecord) -> dict[str, list[str]]:
    """What each export of the run cannot hold (solver.exports.kalibr_losses), from its result."""
    path = run_folder(hub, record) / "result.json"
    if not path.is_file():
        return {}
    try:
        result = load_result(path)
        sizes = {cid: (c.width, c.height) for cid, c in hub.workers[record.station].station.cameras.items()} \
            if record.station in hub.workers else None
        if sizes is None or set(sizes) != set(result.cameras):
            manifest = json.loads((run_folder(hub, record) / "dataset" / "manifest.json").read_text(encoding="utf-8"))
            sizes = {c["id"]: (c["width"], c["height"]) for c in manifest["cameras"]}
        losses = kalibr_losses(result, sizes)
    except (OSError, ValueError, KeyError, DatasetError):
        return {}
    return {"camchain.yaml": losses} if losses else {}


@router.post("/runs", status_code=201, response_model=RunOut, summary="Queue a run (or schedule it for a time)")
def create_run(body: RunCreate, request: Request, caller: Caller = Depends(auth.technician)) -> RunOut:
    hub = hub_of(request)
    station = body.station or (next(iter(hub.workers)) if len(hub.workers) == 1 else None)
    if station is None:
        raise ApiError(422, "invalid", f"name the station: this service has {sorted(hub.workers)}")
    worker = worker_of(hub, station)
    when = body.scheduled_for
    if when is not None:
        if not caller.may(Role.scheduler):
            raise ApiError(403, "forbidden", f"{caller.name} ({caller.role.value}) may start runs but not schedule "
                           "them for a time: that needs the scheduler role")
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
    config = {k: v for k, v in body.config.model_dump(exclude_none=True).items() if v != []}
    config["station"] = station
    navigation = body.config.navigation
    if navigation is not None:
        lo, hi = worker.station.turntable.main_limits_deg
        outside = [h for h in navigation.headings_deg or DEFAULT_HEADINGS if not lo <= h <= hi]
        if outside:
            raise ApiError(422, "invalid", f"navigation headings {outside} are outside the station's main-axis "
                           f"limits [{lo:g}, {hi:g}] deg")
        if navigation.result_of_run is not None:
            source = get_run(hub, navigation.result_of_run)
            path = run_folder(hub, source) / "result.json"
            if source.state is not RunState.done or not path.is_file():
                raise ApiError(409, "conflict", f"run {source.id} is {source.state.value} and has no result to "
                               "navigate with")
            config["navigation"]["result"] = str(path)
    run_id = hub.store.create_run(config, station=station, requested_by=caller.name, scheduled_for=when)
    worker.wake()
    return RunOut.of(hub.store.get_run(run_id))


@router.get("/runs", response_model=list[RunOut], summary="Runs, newest first")
def list_runs(request: Request, state: RunState | None = None, station: str | None = Query(None, max_length=200),
              limit: int = Query(100, ge=1, le=1000), _: Caller = Depends(auth.viewer)) -> list[RunOut]:
    return [RunOut.of(r) for r in hub_of(request).store.list_runs(state=state, station=station, limit=limit)]


@router.get("/runs/{run_id}", response_model=RunDetail, summary="A run with its steps and the prompt waiting")
def run_detail(run_id: str, request: Request, _: Caller = Depends(auth.viewer)) -> RunDetail:
    hub = hub_of(request)
    record = get_run(hub, run_id)
    worker = hub.workers.get(record.station)  # None: a run of a station this service does not drive
    prompt = worker.prompts.get(run_id) if worker and record.state is RunState.waiting_for_operator else None
    if prompt is not None:
        status = worker.engine.prompt_status(run_id, prompt["step"]) or {}
        prompt = PromptOut(**prompt, confirm_allowed=status.pop("confirm_allowed", True),
                           confirm_refusal=status.pop("confirm_refusal", None), requirements=status or None)
    redo = worker.engine.redo_offer(run_id) if worker and record.state is RunState.paused else None
    return RunDetail(**RunOut.of(record).model_dump(), steps=hub.store.steps(run_id), prompt=prompt, redo=redo,
                     last_progress=worker.progress.get(run_id) if worker else None,
                     files=result_files(hub, record), export_warnings=export_warnings(hub, record))


@router.get("/runs/{run_id}/steps", response_model=list[StepRecord])
def run_steps(run_id: str, request: Request, _: Caller = Depends(auth.viewer)) -> list[StepRecord]:
    hub = hub_of(request)
    get_run(hub, run_id)
    return hub.store.steps(run_id)


@router.get("/runs/{run_id}/frames", response_model=list[FrameRecord])
def run_frames(run_id: str, request: Request, _: Caller = Depends(auth.viewer)) -> list[FrameRecord]:
    hub = hub_of(request)
    get_run(hub, run_id)
    return hub.store.frames(run_id)


@router.get("/runs/{run_id}/events", response_model=list[EventRecord], summary="Stored events after a seq")
def run_events(run_id: str, request: Request, after: int = Query(0, ge=0, le=MAX_SEQ), limit: int = Query(1000, ge=1, le=10_000),
               types: str | None = Query(None, max_length=500, description="comma-separated event types to keep"),
               _: Caller = Depends(auth.viewer)) -> list[EventRecord]:
    hub = hub_of(request)
    get_run(hub, run_id)
    events = hub.store.events(run_id, after=after, limit=limit)
    if types:
        wanted = set(types.split(","))
        events = [e for e in events if e.type in wanted]
    return events


def _sse(event: EventRecord) -> bytes:
    data = json.dumps({"seq": event.seq, "time": event.time.isoformat(), "type": event.type,
                       "payload": event.payload}, default=str)
    return (f"id: {event.seq}\n" if event.seq else "").encode() + f"event: {event.type}\ndata: {data}\n\n".encode()


def _replay_page(hub: "Hub", run_id: str, after: int, *, stop_at_end: bool) -> tuple[bytes, int, bool]:
    """The stored events after seq ``after`` (at most ``SSE_REPLAY_PAGE``) as one chunk of SSE
    frames, the seq of the last one (``after`` if none) and whether it is the run's terminal
    ``state`` event (with ``stop_at_end`` the page stops there).

    Called in a worker thread: the event records live only there (a few threads at a time), and
    a stream holds one bytes object per page. A hundred streams replaying at once held a page of
    records each before, and the interpreter kept the arenas of that peak, which grew with the
    run's history (issue 14: RSS +16 % after 20 bursts)."""
    parts: list[bytes] = []
    last = after
    for event in hub.store.events(run_id, after, SSE_REPLAY_PAGE):
        parts.append(_sse(event))
        last = event.seq
        if stop_at_end and ends_run(event):
            return b"".join(parts), last, True
    return b"".join(parts), last, False


async def _gone(request: Request) -> bool:
    """Whether the client went away; asked before every write. The question takes a turn of the
    event loop, in which uvicorn learns of a lost connection (and drops what is sent to it
    afterwards), so at most one write goes to a dead socket: asyncio logs "socket.send() raised
    exception." from the fifth one on."""
    return await request.is_disconnected()


async def _replay(hub: "Hub", request: Request, run_id: str, after: int, *,
                  stop_at_end: bool) -> AsyncIterator[tuple[bytes, int, bool]]:
    """Pages of stored events after ``after`` until the store has no more, the client is gone or
    (with ``stop_at_end``) the run's end: (chunk, its last seq, whether it ends the run)."""
    while True:
        chunk, last, end = await asyncio.to_thread(_replay_page, hub, run_id, after, stop_at_end=stop_at_end)
        if not chunk or await _gone(request):
            return
        yield chunk, last, end
        if end:
            return
        after = last


async def _stored_events(hub: "Hub", request: Request, run_id: str, after: int) -> AsyncIterator[bytes]:
    """What the store holds after ``after``, page by page, then the end (a finished run, or one
    this service does not drive)."""
    async for chunk, _last, _end in _replay(hub, request, run_id, after, stop_at_end=False):
        yield chunk


@router.get("/runs/{run_id}/events/stream", summary="Live events (Server-Sent Events); resumes after Last-Event-ID",
            response_class=StreamingResponse, responses={200: {"content": {"text/event-stream": {}}}})
async def run_event_stream(run_id: str, request: Request, after: int | None = Query(None, ge=0, le=MAX_SEQ),
                           last_event_id: str | None = Header(None, max_length=20),
                           _: Caller = Depends(auth.viewer)) -> StreamingResponse:
    """The stream ends after the run's terminal ``state`` event; for a run already finished, after
    what follows Last-Event-ID (nothing, when the client had it all: it does not wait for more).
    A client that goes away is noticed before the next write (within ``SSE_POLL_S`` when no event
    comes) and its subscription closed, without a write to its dead socket."""
    hub = hub_of(request)
    record = await asyncio.to_thread(get_run, hub, run_id)
    start = after if after is not None else int(last_event_id) if (last_event_id or "").isdigit() else 0
    start = min(start, MAX_SEQ)
    worker = hub.workers.get(record.station)
    subscription = None
    if worker is not None and record.state not in TERMINAL:
        # live events only: the stored ones are replayed page by page below, so a client that leaves
        # at once (or a hundred of them) never costs the run's whole history in memory
        subscription = await asyncio.to_thread(worker.engine.subscribe, run_id)
        # it may have ended between the two reads, its last event at or before ``start``: nothing would come
        if (await asyncio.to_thread(hub.store.get_run, run_id)).state in TERMINAL:
            subscription.close()
            subscription = None
    if subscription is None:
        return StreamingResponse(_stored_events(hub, request, run_id, start), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    async def stream() -> AsyncIterator[bytes]:
        loop = asyncio.get_running_loop()
        last, quiet_s, looked = start, 0.0, loop.time()
        try:
            yield b"retry: 2000\n\n"
            # first what the store holds after ``start`` (the subscription keeps what comes meanwhile)
            async for chunk, last, end in _replay(hub, request, run_id, last, stop_at_end=True):
                yield chunk
                if end:
                    return
            if await _gone(request):
                return
            while True:
                # the server drops what is sent to a client gone, without an error: look, busy or not
                if loop.time() - looked >= SSE_POLL_S:
                    looked = loop.time()
                    if await _gone(request):
                        return
                try:
                    event = await asyncio.wait_for(subscription.__anext__(), SSE_POLL_S)
                except TimeoutError:  # the subscription keeps what arrives meanwhile: nothing is lost
                    quiet_s += SSE_POLL_S
                    if quiet_s >= SSE_KEEPALIVE_S:
                        quiet_s = 0.0
                        if await _gone(request):
                            return
                        yield b": keep-alive\n\n"
                    continue
                except StopAsyncIteration:
                    return
                if event.type == "lagged":  # the buffer overflowed: fill the gap from the store, in order
                    async for chunk, last, end in _replay(hub, request, run_id, last, stop_at_end=True):
                        yield chunk
                        if end:
                            return
                    continue
                if event.seq <= last:
                    continue
                if await _gone(request):
                    return
                last = event.seq
                yield _sse(event)
        finally:
            subscription.close()

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


def _act_on_orphan(hub: "Hub", record: RunRecord, action: str) -> Accepted:
    """A run of a station this service does not drive (renamed, removed): nothing executes it, so
    an abort ends it at once, with the reason; pause and resume say why they cannot be done."""
    if action != "abort":
        raise ApiError(409, "conflict", f"run {record.id} belongs to station {record.station!r}, which this service "
                       f"does not drive (it has {sorted(hub.workers)}): it cannot be {action}d; abort it")
    if record.state in TERMINAL:
        raise ApiError(409, "conflict", f"run {record.id} is {record.state.value} already")
    if record.state in ACTIVE:  # another process may be executing it: only that process can abort it
        raise ApiError(409, "conflict", f"run {record.id} is {record.state.value} on station {record.station!r}, "
                       "which another process drives: abort it there")
    message = f"aborted through the API: its station {record.station!r} is not driven by this service"
    state = hub.store.set_state(record.id, RunState.aborted, message).state
    hub.store.append_event(record.id, "state", {"state": state.value, "message": message})
    return Accepted(run_id=record.id, action=action, state=state)


def _act(hub: "Hub", run_id: str, action: str, step: str | None = None) -> Accepted:
    record = get_run(hub, run_id)
    if record.station not in hub.workers:
        return _act_on_orphan(hub, record, action)
    worker = worker_of(hub, record.station)
    executing = run_id in worker.engine.active()
    try:
        if action == "pause":
            if not executing:
                raise ApiError(409, "conflict", f"run {run_id} is {record.state.value}: only an executing run "
                               "can be paused")
            worker.engine.pause(run_id)
        elif action == "resume":
            worker.resume(run_id)
        elif action == "abort":
            if record.state in TERMINAL:
                raise ApiError(409, "conflict", f"run {run_id} is {record.state.value} already")
            worker.engine.abort(run_id)
        elif action == "redo":
            if not executing:
                raise ApiError(409, "conflict", f"run {run_id} is {record.state.value}: only a paused run whose step "
                               "failed for want of data can redo it")
            worker.engine.redo(run_id, step)
    except (ValueError, StationBusy) as exc:
        raise ApiError(409, "conflict", str(exc)) from None
    except TimeoutError:
        raise ApiError(504, "timeout", f"station {record.station} did not answer; try again") from None
    return Accepted(run_id=run_id, action=action, state=hub.store.get_run(run_id).state)


@router.post("/runs/{run_id}/pause", response_model=Accepted, summary="Pause at the next safe point")
def pause_run(run_id: str, request: Request, _: Caller = Depends(auth.technician)) -> Accepted:
    return _act(hub_of(request), run_id, "pause")


@router.post("/runs/{run_id}/resume", response_model=Accepted,
             summary="Resume a paused run, or run an interrupted one again")
def resume_run(run_id: str, request: Request, _: Caller = Depends(auth.technician)) -> Accepted:
    return _act(hub_of(request), run_id, "resume")


@router.post("/runs/{run_id}/abort", response_model=Accepted,
             summary="Abort (the table is stopped and the laser turned off)")
def abort_run(run_id: str, request: Request, _: Caller = Depends(auth.technician)) -> Accepted:
    return _act(hub_of(request), run_id, "abort")


@router.post("/runs/{run_id}/redo", response_model=Accepted,
             summary="Redo the step that failed for want of data (or, with a body naming it, an earlier step of the "
                     "run); nothing taken before is lost")
def redo_run(run_id: str, request: Request, body: RedoRequest | None = None,
             _: Caller = Depends(auth.technician)) -> Accepted:
    return _act(hub_of(request), run_id, "redo", body.step if body is not None else None)


@router.post("/runs/{run_id}/confirm", response_model=Accepted, summary="Answer the operator step waiting")
def confirm_step(run_id: str, body: ConfirmRequest, request: Request,
                 _: Caller = Depends(auth.technician)) -> Accepted:
    hub = hub_of(request)
    record = get_run(hub, run_id)
    worker = worker_of(hub, record.station)
    try:
        worker.engine.confirm(run_id, body.step, body.inputs)
    except ConfirmRefused as exc:  # the step would refuse it: the prompt keeps waiting
        raise ApiError(422, "refused", str(exc)) from None
    except ValueError as exc:
        raise ApiError(409, "conflict", str(exc)) from None
    return Accepted(run_id=run_id, action="confirm", state=hub.store.get_run(run_id).state)


@router.get("/runs/{run_id}/result", summary="The result document (DATASET.md), method=joint",
            response_class=Response, responses={200: {"content": {"application/json": {}}}})
def run_result(run_id: str, request: Request, method: str = Query("joint", pattern="^(joint|paper)$"),
               _: Caller = Depends(auth.viewer)) -> Response:
    hub = hub_of(request)
    record = get_run(hub, run_id)
    name = "result.json" if method == "joint" else "result-paper.json"
    path = run_folder(hub, record) / name
    if not _plain_file(path):  # a link planted in the folder is never followed
        raise ApiError(404, "not_found", f"run {run_id} has no {method} result yet (it is {record.state.value})")
    return Response(path.read_bytes(), media_type="application/json")


@router.get("/runs/{run_id}/files/{name}", summary="One result file: result.json, result-paper.json, "
            "covariance.json (docs/FORMATS.md), report.html (the certificate), camchain.yaml (Kalibr), "
            "camera-<id>.yml (OpenCV), run.log", response_class=FileResponse,
            responses={200: {"content": {"application/json": {}, "text/html": {}, "text/plain": {}}}})
def run_file(run_id: str, name: str, request: Request, _: Caller = Depends(auth.viewer)) -> FileResponse:
    hub = hub_of(request)
    record = get_run(hub, run_id)
    files = result_files(hub, record)
    if name not in files:  # a fixed list from the folder itself: no path from the request reaches the disk
        raise ApiError(404, "not_found", f"run {run_id} has no file {shown(name)}; it has {files}")
    media = ("application/json" if name.endswith(".json") else "text/html; charset=utf-8" if name.endswith(".html")
             else "text/plain; charset=utf-8")
    folder = run_folder(hub, record)
    path = folder / name
    if path.is_symlink() or not path.resolve().is_relative_to(folder.resolve()):  # checked again: links never
        raise ApiError(404, "not_found", f"run {run_id} has no file {name!r}; it has {files}")
    return FileResponse(path, media_type=media, filename=name)


def _zip_folder(folder: Path, run_id: str) -> Path:
    fd = tempfile.NamedTemporaryFile(prefix=f"mfns-{run_id}-", suffix=".zip", delete=False)
    with fd, zipfile.ZipFile(fd, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        root = folder.resolve()
        for path in sorted(folder.rglob("*")):
            if path.is_symlink() or not path.is_file():
                continue  # a link could point anywhere: never followed
            if not path.resolve().is_relative_to(root):
                continue
            z.write(path, f"{run_id}/{path.relative_to(folder).as_posix()}")
    return Path(fd.name)


@router.get("/runs/{run_id}/folder.zip", summary="The run folder (capture, result, exports, log) as a zip",
            response_class=StreamingResponse, responses={200: {"content": {"application/zip": {}}}})
async def run_zip(run_id: str, request: Request, _: Caller = Depends(auth.viewer)) -> StreamingResponse:
    hub = hub_of(request)
    record = await asyncio.to_thread(get_run, hub, run_id)
    folder = run_folder(hub, record)
    if not folder.is_dir():
        raise ApiError(404, "not_found", f"run {run_id} has no folder yet (it is {record.state.value})")
    path = await asyncio.to_thread(_zip_folder, folder, run_id)

    async def chunks() -> AsyncIterator[bytes]:
        try:  # the temporary zip goes when the answer ends, also when the client leaves half way
            with open(path, "rb") as f:
                while chunk := await asyncio.to_thread(f.read, 1 << 20):
                    yield chunk
        finally:
            path.unlink(missing_ok=True)

    return StreamingResponse(chunks(), media_type="application/zip",
                             headers={"Content-Disposition": f'attachment; filename="mfns-run-{run_id}.zip"',
                                      "Content-Length": str(path.stat().st_size)})


@router.get("/runs/{run_id}/residuals", summary="Residuals per frame, per camera, and as vectors over each image "
            "(turntable frames re-predicted from the result alone)")
async def run_residuals_route(run_id: str, request: Request, _: Caller = Depends(auth.viewer)) -> dict[str, Any]:
    hub = hub_of(request)
    record = await asyncio.to_thread(get_run, hub, run_id)
    folder = run_folder(hub, record)
    if not (folder / "result.json").is_file():
        raise ApiError(404, "not_found", f"run {run_id} has no result yet (it is {record.state.value})")
    try:
        return await asyncio.to_thread(run_residuals, folder)
    except (DatasetError, ValueError) as exc:
        raise ApiError(409, "conflict", f"the residuals of run {run_id} cannot be computed: {exc}") from None
