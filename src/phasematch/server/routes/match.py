"""POST /v1/match: a window of the source character -> what the target plays next."""

from __future__ import annotations

import json

import numpy as np
import orjson
from fastapi import APIRouter, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

from phasematch import wire
from phasematch.server import service
from phasematch.server.errors import ApiError, error_body, refusal, validation_detail
from phasematch.server.matcher import MatchQueue
from phasematch.server.schemas import (
    MAX_FRAMES,
    MAX_JOINTS,
    BinaryHeader,
    MatchOptions,
    MatchPublic,
)
from phasematch.server.state import ServerState, search_threads

router = APIRouter(prefix="/match", tags=["match"])

ERRORS = {400: {"description": "malformed binary body or continuation token"},
          404: {"description": "unknown session (`session`: expired, closed or on another worker)"},
          413: {"description": "body larger than the limit"},
          415: {"description": "neither JSON nor the binary body"},
          422: {"description": "invalid request (shape, NaN, unknown character, ...)"}}

REQUEST_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/MatchRequest"}},
        wire.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"},
                          "description": wire.__doc__},
    },
}


def _numbers_only(rows) -> bool:
    """Every coordinate a JSON number: numpy converts true and "1.5" without a word (the
    schema says number). One pass over the nested lists, about 60 us for a window."""
    try:
        for frame in rows:
            for joint in frame:
                for v in joint:
                    # None: numpy's NaN, refused below as not finite, by name
                    if type(v) is not float and type(v) is not int and v is not None:
                        return False
    except TypeError:
        return False
    return True


def as_positions(rows) -> np.ndarray:
    """Parsed JSON positions -> (frames, joints, 3) float64; raises ApiError naming the problem."""
    try:
        positions = np.asarray(rows, dtype=np.float64)
    except (ValueError, TypeError):
        raise ApiError(422, "bad_shape", "positions must be a frames x joints x 3 array of "
                       "numbers with the same number of joints in every frame") from None
    shape = positions.shape
    if positions.ndim == 3 and not _numbers_only(rows):
        raise ApiError(422, "bad_shape", "positions must be numbers (not strings or booleans, "
                       "which numpy would convert)")
    if (positions.ndim != 3 or shape[2] != 3 or not 1 <= shape[0] <= MAX_FRAMES
            or not 1 <= shape[1] <= MAX_JOINTS):
        raise ApiError(422, "invalid_request", f"positions: expected frames (1 to {MAX_FRAMES}) "
                       f"x joints (1 to {MAX_JOINTS}) x 3, got {'x'.join(map(str, shape))}")
    return positions


def decode_json(body: bytes) -> tuple[MatchOptions, np.ndarray]:
    """A JSON match body. orjson parses it, pydantic checks every field but `positions`, numpy
    takes those (pydantic over a window's 2,000 floats cost 0.3 ms a request; this, 0.17)."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        try:  # NaN and Infinity as Python writes them: refused below as not finite, by name
            data = json.loads(body)
        except (ValueError, RecursionError) as exc:
            raise ApiError(422, "invalid_request", f"the body is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ApiError(422, "invalid_request", "the body must be a JSON object")
    if "positions" not in data:
        raise ApiError(422, "invalid_request", "positions: Field required")
    rows = data.pop("positions")
    try:
        opts = MatchOptions.model_validate(data)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from None
    return opts, as_positions(rows)


def decode_binary(body: bytes) -> tuple[BinaryHeader, np.ndarray]:
    """A binary match body (`phasematch.wire`): its header checked by pydantic, a body that
    does not follow the layout refused as bad_binary."""
    try:
        head, data = wire.split_match(body)
    except wire.WireError as exc:
        raise ApiError(400, "bad_binary", str(exc)) from None
    try:
        header = BinaryHeader.model_validate_json(head)
    except ValidationError as exc:
        detail = "header: " + validation_detail(exc.errors())
        raise ApiError(422, "invalid_request", detail) from None
    try:
        return header, wire.match_positions(data, header.frames, header.joint_count)
    except wire.WireError as exc:
        raise ApiError(400, "bad_binary", str(exc)) from None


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
    try:
        body = await request.body()
    except ClientDisconnect:  # nobody is left to answer; not a server error
        return Response(status_code=400)
    return Response(await answer(request.app.state.server, request.headers.get("content-type"),
                                 body), media_type="application/json")


async def answer(state, content_type: str | None, body: bytes) -> bytes:
    """The JSON answer to a match body (JSON when no Content-Type); raises what parsing or
    matching raised."""
    kind = (content_type or "application/json").split(";", 1)[0].strip().lower()
    # orjson: a twelfth of JSONResponse's time (json.dumps) on the event loop
    return orjson.dumps(await matcher(state).submit(kind, body))


def matcher(state: ServerState) -> MatchQueue:
    """The state's match thread, started by the first match body (in the event loop)."""
    if state.matcher is None:
        state.matcher = MatchQueue(lambda kind, body: parse(state, kind, body),
                                   lambda pending: service.match_batch(state, pending),
                                   setup=lambda: search_threads(state.settings.threads))
    return state.matcher


class MatchEndpoint:
    """Pure ASGI middleware that answers POST /v1/match itself, ahead of FastAPI's routing.

    The match thread waits for the event loop's turn of the GIL, so the event loop's time
    per request caps the throughput: FastAPI's exception, routing and endpoint layers cost
    it about half of its time per match request (binary throughput rose 11-25% without
    them). app.py installs it inside Guard, whose body limit and metrics apply as before;
    errors leave as the app's handlers write them (errors.refusal). The APIRoute above
    documents the route in the OpenAPI schema and runs the same `answer`.
    """

    def __init__(self, app, path: str):
        self.app, self.path = app, path

    async def __call__(self, scope, receive, send):
        if (scope["type"] != "http" or scope["method"] != "POST"
                or scope["path"] not in (self.path, scope.get("root_path", "") + self.path)):
            return await self.app(scope, receive, send)
        scope["route"] = self  # Guard labels the metrics with the path (no path parameters)
        content_type = next((value.decode("latin-1") for name, value in scope["headers"]
                             if name == b"content-type"), None)
        headers = [(b"content-type", b"application/json")]
        try:
            chunks, more = [], True
            while more:
                message = await receive()  # Guard's: raises ApiError past the body limit
                if message["type"] == "http.disconnect":  # nobody is left to answer
                    return await _send(send, 400, b"", [])
                chunks.append(message.get("body", b""))
                more = message.get("more_body", False)
            status, out = 200, await answer(scope["app"].state.server, content_type,
                                            b"".join(chunks))
        except Exception as exc:
            refused = refusal(exc)
            if refused is None:
                raise  # a bug: ServerErrorMiddleware answers 500
            status, code, detail, extra = refused
            out = error_body(code, detail)
            headers += [(k.lower().encode("latin-1"), v.encode("latin-1"))
                        for k, v in (extra or {}).items()]
        await _send(send, status, out, headers)


async def _send(send, status: int, body: bytes, headers: list) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": headers + [(b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def parse(state, kind: str, body: bytes) -> service.Pending:
    """The body (binary or JSON) -> a checked request; raises ApiError on bad input."""
    if kind == wire.MEDIA_TYPE:
        opts, positions = decode_binary(body)
    elif kind == "application/json" or kind.endswith("+json"):
        opts, positions = decode_json(body)
    else:
        raise ApiError(415, "unsupported_media_type", f"send application/json or "
                       f"{wire.MEDIA_TYPE}, not {kind!r}")
    return service.match_prepare(state, opts, positions)
