"""POST /v1/match: a window of the source character -> what the target plays next."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

from phasematch.server import binary, service
from phasematch.server.errors import ApiError
from phasematch.server.schemas import MatchPublic, MatchRequest

router = APIRouter(prefix="/match", tags=["match"])

ERRORS = {400: {"description": "malformed binary body or continuation token"},
          413: {"description": "body larger than the limit"},
          415: {"description": "neither JSON nor the binary body"},
          422: {"description": "invalid request (shape, NaN, unknown character, ...)"}}

REQUEST_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/MatchRequest"}},
        binary.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"},
                            "description": binary.__doc__},
    },
}


def as_positions(rows) -> np.ndarray:
    try:
        return np.asarray(rows, dtype=np.float64)
    except ValueError:
        raise ApiError(422, "bad_shape", "positions must be a frames x joints x 3 array with "
                       "the same number of joints in every frame") from None


@router.post("", response_model=MatchPublic, responses=ERRORS,
             openapi_extra={"requestBody": REQUEST_BODY},
             summary="Match a window of the source character against a target database")
async def post_match(request: Request) -> Response:
    """JSON body (`MatchRequest`) or the binary body (see the octet-stream description).
    Pass the returned `continuation` with the next window of the stream so the target
    keeps playing from where the last segment ended."""
    # No Depends (FastAPI runs a plain-def dependency in its thread pool: one more hop).
    # Parsing and matching run in the server's one match thread (server.matcher), in
    # arrival order, the requests waiting together embedded in one encoder call: the event
    # loop keeps reading requests meanwhile (run inline, the 64-connection p99 was 1.4 s).
    state = request.app.state.server
    kind = request.headers.get("content-type", "application/json").split(";", 1)[0].strip().lower()
    try:
        body = await request.body()
    except ClientDisconnect:  # nobody is left to answer; not a server error
        return Response(status_code=400)
    return JSONResponse(await state.matcher.submit(kind, body))


def parse(state, kind: str, body: bytes) -> service.Pending:
    """The body (binary or JSON) -> a checked request; raises ApiError on bad input."""
    if kind == binary.MEDIA_TYPE:
        opts, positions = binary.decode_match(body)
    elif kind == "application/json" or kind.endswith("+json"):
        try:
            opts = MatchRequest.model_validate_json(body)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors()) from None
        positions = as_positions(opts.positions)
    else:
        raise ApiError(415, "unsupported_media_type", f"send application/json or "
                       f"{binary.MEDIA_TYPE}, not {kind!r}")
    return service.match_prepare(state, opts, positions)
