"""Every error the API returns is JSON: ``{"error": <code>, "message": <what to do>}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)


class ErrorBody(BaseModel):
    error: str
    message: str


#: the error statuses any operation may answer, for the OpenAPI document
ERROR_RESPONSES: dict[int | str, dict] = {code: {"model": ErrorBody} for code in (400, 401, 403, 404, 409, 413, 415, 422,
                                                                                 503, 504)}


class ApiError(Exception):
    def __init__(self, status: int, error: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.error, self.message, self.headers = status, error, message, headers


def _json(status: int, error: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    if len(message) > MAX_MESSAGE_CHARS:  # never echo a huge input back
        message = message[:MAX_MESSAGE_CHARS] + f"... ({len(message)} characters)"
    return JSONResponse({"error": error, "message": message}, status_code=status, headers=headers)


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = [str(p) for p in e.get("loc", ()) if p not in ("body", "query", "path")]
        parts.append(f"{'.'.join(loc) or 'request'}: {e.get('msg')}")
    return "; ".join(parts) or "the request is not valid"


_STATUS_CODES = {400: "bad_request", 401: "unauthenticated", 403: "forbidden", 404: "not_found",
                 405: "method_not_allowed", 409: "conflict", 413: "too_large", 415: "unsupported_media_type",
                 422: "invalid", 503: "unavailable", 504: "timeout"}


def _content_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()[:100]


def _body_not_json(request: Request, exc: RequestValidationError) -> bool:
    """The body was not read as JSON (no or another Content-Type): the whole body is the raw bytes."""
    return _content_type(request) != "application/json" and any(
        tuple(e.get("loc", ())) == ("body",) and isinstance(e.get("input"), (bytes, str)) for e in exc.errors())


MAX_MESSAGE_CHARS = 4000


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, exc.error, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        if _body_not_json(request, exc):
            return _json(415, "unsupported_media_type", "send the body as JSON, with Content-Type: "
                         f"application/json (got {_content_type(request) or 'no Content-Type'})")
        return _json(422, "invalid", _validation_message(exc))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such resource; see /docs for the API"
        return _json(exc.status_code, _STATUS_CODES.get(exc.status_code, "error"), message,
                     getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error in %s %s", request.method, request.url.path)
        return _json(500, "internal", f"the service failed unexpectedly ({type(exc).__name__}); "
                     "the service log has the details")
