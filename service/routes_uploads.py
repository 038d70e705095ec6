"""Solve a capture folder made elsewhere: upload it as a zip, get the result document back."""

from __future__ import annotations

import asyncio
import json
import shutil
import tempfile
import uuid
from pathlib import Path

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response

from service import auth
from service.auth import Caller
from service.errors import ERROR_RESPONSES, ApiError
from service.routes_runs import hub_of
from service.uploads import UploadError, unpack_capture
from solver.dataset import DatasetError, load_dataset, to_json
from solver.pipeline import solve_dataset

router = APIRouter(tags=["uploads"], responses=ERROR_RESPONSES)
UPLOAD_PATH = "/uploads/solve"


def _solve(zip_path: Path, folder: Path, method: str, max_unpacked_bytes: int) -> bytes:
    """The result document; the rejected frames' reasons name files relative to the zip, never the
    service's folders."""
    root = unpack_capture(zip_path, folder, max_unpacked_bytes=max_unpacked_bytes)
    result = solve_dataset(load_dataset(root), method)
    if result.rejected_frames:
        result = result.model_copy(update={"rejected_frames": {
            k: _without_server_paths(v, folder, zip_path.parent) for k, v in result.rejected_frames.items()}})
    return to_json(result)


def _without_server_paths(message: str, folder: Path, uploads: Path) -> str:
    """The message with the service's own folders taken out: names relative to the zip stay."""
    prefixes = [top for f in (folder.resolve(), folder) for top in _tops(f)] + [folder.resolve(), folder]
    for prefix in prefixes:
        message = message.replace(f"{prefix}/", "")
    for root in (folder.resolve(), folder, uploads.resolve(), uploads):
        message = message.replace(f"{root}/", "").replace(str(root), "the upload")
    return message


def _tops(folder: Path) -> list[Path]:
    """The unpacked folder's one top-level folder (the zip's), if any: names inside it are the client's."""
    try:
        return [p for p in folder.iterdir() if p.is_dir()] if folder.is_dir() else []
    except OSError:
        return []


@router.post(UPLOAD_PATH, response_class=Response, summary="Upload a capture folder (zip, DATASET.md) and solve it",
             openapi_extra={"requestBody": {"required": True, "content": {"application/zip": {
                 "schema": {"type": "string", "format": "binary"}}}}},
             responses={200: {"content": {"application/json": {}}}})
async def upload_and_solve(request: Request, method: str = Query("joint", pattern="^(joint|paper)$"),
                           _: Caller = Depends(auth.technician)) -> Response:
    hub = hub_of(request)
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/zip":
        raise ApiError(415, "unsupported_media_type", "send the capture folder as a zip, Content-Type: application/zip")
    uploads = hub.settings.runs_root.parent / "uploads"
    uploads.mkdir(parents=True, exist_ok=True)
    upload_id = uuid.uuid4().hex[:12]
    folder = uploads / upload_id
    try:
        with tempfile.NamedTemporaryFile(dir=uploads, suffix=".zip") as tmp:
            async for chunk in request.stream():  # the body limit is enforced by the app's middleware
                await asyncio.to_thread(tmp.write, chunk)
            await asyncio.to_thread(tmp.flush)
            async with request.app.state.solve_slot:  # a solve takes both cores for seconds: the others wait
                data = await asyncio.to_thread(_solve, Path(tmp.name), folder, method,
                                               # PNG frames do not shrink in a zip: twice the upload limit
                                               # unpacked is generous, a bomb is not
                                               2 * hub.settings.max_upload_bytes)
    except (UploadError, DatasetError) as exc:
        raise ApiError(422, "invalid", _without_server_paths(str(exc), folder, uploads)) from None
    except ValueError as exc:  # the solver's refusals (observability, too few frames, ...)
        raise ApiError(422, "invalid", f"the solver refused: {_without_server_paths(str(exc), folder, uploads)}") from None
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ApiError(422, "invalid", f"the zip could not be unpacked: {reason}") from None
    finally:
        await asyncio.to_thread(shutil.rmtree, folder, True)  # the result goes back in the answer
    rejected = json.loads(data).get("rejected_frames", {})
    return Response(data, media_type="application/json", headers={"X-Rejected-Frames": str(len(rejected))})
