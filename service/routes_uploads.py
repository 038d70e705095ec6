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
    root = unpack_capture(zip_path, folder, max_unpacked_bytes=max_unpacked_bytes)
    return to_json(solve_dataset(load_dataset(root), method))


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
        raise ApiError(422, "invalid", str(exc)) from None
    except ValueError as exc:  # the solver's refusals (observability, too few frames, ...)
        raise ApiError(422, "invalid", f"the solver refused: {exc}") from None
    except OSError as exc:
        raise ApiError(422, "invalid", f"the zip could not be unpacked: {exc}") from None
    finally:
        await asyncio.to_thread(shutil.rmtree, folder, True)  # the result goes back in the answer
    rejected = json.loads(data).get("rejected_frames", {})
    return Response(data, media_type="application/json", headers={"X-Rejected-Frames": str(len(rejected))})
