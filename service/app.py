"""The FastAPI application: the REST API under /api, live events as Server-Sent Events, the UI at /.

``create_app(settings, stations)`` builds it around one SQLite run store and one
:class:`~service.worker.StationWorker` per station; the workers start with the app and stop
with it. Everything but /api/health, the OpenAPI document and the static UI needs a bearer
token (service.auth); every error is JSON ``{"error", "message"}`` (service.errors).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
from contextlib import asynccontextmanager
from pathlib import Path
from typing import AsyncIterator

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from drivers.station_file import StationFile
from procedures.store import SqliteRunStore, StoreError
from service import errors
from service.auth import TokenTable
from service.routes_commission import router as commission_router
from service.routes_runs import router as runs_router
from service.routes_stations import router as stations_router
from service.routes_uploads import UPLOAD_PATH
from service.routes_uploads import router as uploads_router
from service.settings import ServiceSettings, Token
from service.worker import StationWorker

log = logging.getLogger(__name__)
WEB_ROOT = Path(__file__).resolve().parents[1] / "web"


class Hub:
    """What the routes share: the settings, the run store and the station workers."""

    def __init__(self, settings: ServiceSettings, stations: list[StationFile], tokens: list[Token], *,
                 worker_options: dict | None = None) -> None:
        if not stations:
            raise ValueError("the service needs at least one station")
        names = [s.name for s in stations]
        if len(set(names)) != len(names):
            raise ValueError(f"station names must be unique, got {names}")
        self.settings = settings
        settings.db.parent.mkdir(parents=True, exist_ok=True)
        # The API's requests wait at most 3 s for a database another process holds, then answer 503;
        # the engine's writes (a frame, a step) wait as long as the store's default, 10 s.
        self.store = SqliteRunStore(settings.db, busy_timeout_ms=3000)
        self.engine_store = SqliteRunStore(settings.db)
        self.workers = {s.name: StationWorker(s, self.engine_store, settings.runs_root, **(worker_options or {}))
                        for s in stations}
        self.tokens = TokenTable(tokens)

    def start(self) -> None:
        """Mark every unfinished run interrupted (those of stations no longer served too: their
        process stopped with this one's, and nothing else would ever end them), then start the
        workers."""
        for run_id in self.store.mark_interrupted():
            log.warning("run %s was unfinished when the service stopped: it is interrupted now; resume it or "
                        "abort it", run_id)
        for w in self.workers.values():
            w.start()

    def stop(self) -> None:
        for w in self.workers.values():
            w.stop()
        self.store.close()
        self.engine_store.close()


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` (``upload_bytes`` for the upload paths) with 413,
    whether or not they declare a length."""

    def __init__(self, app: ASGIApp, max_bytes: int, upload_bytes: int, upload_paths: tuple[str, ...]) -> None:
        self.app, self.default_bytes, self.upload_bytes, self.upload_paths = app, max_bytes, upload_bytes, upload_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.upload_bytes if scope.get("path") in self.upload_paths else self.default_bytes
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await self._too_large(send, limit)
            return
        seen = 0

        async def counting() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _TooLarge(limit)
            return message

        try:
            await self.app(scope, counting, send)
        except _TooLarge:
            await self._too_large(send, limit)

    async def _too_large(self, send: Send, limit: int) -> None:
        response = JSONResponse({"error": "too_large", "message": f"the request body is over {limit} "
                                 "bytes, the service's limit"}, status_code=413)
        await response({"type": "http"}, _no_receive, send)


class _TooLarge(StarletteHTTPException):
    """Raised while the app reads a body: FastAPI passes HTTP exceptions on (any other becomes 400)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body is over {limit} bytes, the service's limit")


async def _no_receive() -> Message:  # pragma: no cover - a JSONResponse never reads
    return {"type": "http.disconnect"}


class SecurityHeaders:
    """``X-Content-Type-Options: nosniff`` on every answer and a Content-Security-Policy on all but
    the API docs. Plain ASGI (not ``@app.middleware("http")``, whose BaseHTTPMiddleware keeps a
    streaming answer's generator blocked for ever once its client has gone: every dropped SSE
    stream kept its subscription and buffer)."""

    CSP = (b"default-src 'self'; img-src 'self' blob: data:; style-src 'self'; frame-ancestors 'none'")

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        docs = scope.get("path", "").startswith(("/docs", "/redoc"))

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers") or [])
                names = {k.lower() for k, _ in headers}
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                if not docs and b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", self.CSP))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


def create_app(settings: ServiceSettings, stations: list[StationFile], tokens: list[Token] | None = None, *,
               worker_options: dict | None = None) -> FastAPI:
    hub = Hub(settings, stations, tokens if tokens is not None else settings.tokens, worker_options=worker_options)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        hub.start()
        try:
            yield
        finally:
            hub.stop()

    app = FastAPI(title="MFNS calibration station", version="1",
                  description="Runs of the CPC calibration (Sensors 2017, 17, 655) on this lab's stations. "
                              "Send `Authorization: Bearer <token>`; roles: viewer < technician < scheduler < admin.",
                  lifespan=lifespan)
    app.state.hub = hub
    app.state.preview_tasks = {}  # live views being made, by (station, camera, corners, width): routes_stations
    app.state.tokens = hub.tokens
    app.state.solve_slot = asyncio.Semaphore(1)  # uploads are solved one at a time
    errors.install(app)

    @app.exception_handler(sqlite3.OperationalError)
    async def database_busy(_request: Request, exc: sqlite3.OperationalError) -> JSONResponse:
        if "locked" in str(exc) or "busy" in str(exc):
            return JSONResponse({"error": "unavailable", "message": "the run database is locked by another "
                                 "process; nothing was changed; try again in a few seconds"}, status_code=503,
                                headers={"Retry-After": "5"})
        log.exception("database error")
        return JSONResponse({"error": "internal", "message": f"database error: {exc}"}, status_code=500)

    @app.exception_handler(StoreError)
    async def store_error(_request: Request, exc: StoreError) -> JSONResponse:
        return JSONResponse({"error": "conflict", "message": str(exc)}, status_code=409)

    app.include_router(runs_router, prefix="/api")
    app.include_router(stations_router, prefix="/api")
    app.include_router(uploads_router, prefix="/api")
    app.include_router(commission_router, prefix="/api")
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, upload_bytes=settings.max_upload_bytes,
                       upload_paths=("/api" + UPLOAD_PATH,))
    if settings.cors_origins:  # closed unless configured: no CORS headers at all
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_credentials=False,
                           allow_methods=["GET", "POST", "PUT", "DELETE"],
                           allow_headers=["Authorization", "Content-Type", "Last-Event-ID"])

    app.add_middleware(SecurityHeaders)
    if WEB_ROOT.is_dir():
        with contextlib.suppress(RuntimeError):
            app.mount("/", StaticFiles(directory=WEB_ROOT, html=True), name="web")
    return app
