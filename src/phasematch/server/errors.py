"""Every error leaves as `{"error": code, "detail": sentence}` with a 4xx status.

    ApiError(HTTPException)        raised by routes, deps and middleware
    MatchRequestError (engine)     -> 422, its own code
    RequestValidationError         -> 422 "invalid_request", the first problem as the detail
    StarletteHTTPException         -> its status ("not_found", "method_not_allowed", ...)
"""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from phasematch.engine import MatchRequestError

log = logging.getLogger("phasematch.server")

STATUS_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
                405: "method_not_allowed", 413: "body_too_large", 415: "unsupported_media_type",
                422: "invalid_request", 503: "not_ready"}


class ApiError(HTTPException):
    def __init__(self, status: int, code: str, detail: str, headers: dict | None = None):
        super().__init__(status_code=status, detail=detail, headers=headers)
        self.code = code


def error_body(code: str, detail: str) -> bytes:
    return json.dumps({"error": code, "detail": detail}).encode()


def error_response(status: int, code: str, detail: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status, headers=headers)


def _location(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body",)]
    return ".".join(parts) or "body"


def validation_detail(errors) -> str:
    if not errors:
        return "the request is invalid"
    first = errors[0]
    where = _location(first.get("loc", ()))
    msg = str(first.get("msg", "invalid value"))
    more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
    return f"{where}: {msg}{more}"


def refusal(exc: Exception) -> tuple[int, str, str, dict | None] | None:
    """(status, code, detail, headers) of a refused request's exception (ApiError,
    MatchRequestError, RequestValidationError); None for any other exception."""
    if isinstance(exc, ApiError):
        return exc.status_code, exc.code, str(exc.detail), exc.headers
    if isinstance(exc, MatchRequestError):
        return 422, exc.code, exc.detail, None
    if isinstance(exc, RequestValidationError):
        return 422, "invalid_request", validation_detail(exc.errors()), None
    return None


def install_handlers(app: FastAPI) -> None:
    async def _refused(request: Request, exc: Exception):
        return error_response(*refusal(exc))

    for kind in (ApiError, MatchRequestError, RequestValidationError):
        app.add_exception_handler(kind, _refused)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = STATUS_CODES.get(exc.status_code, "error")
        detail = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        return error_response(exc.status_code, code, detail, getattr(exc, "headers", None))
