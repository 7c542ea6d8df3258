"""Pure ASGI middleware (no BaseHTTPMiddleware: it costs more than a match's search).

`Guard` counts and times every request by route template and status, and refuses a body
larger than the limit: by its Content-Length first, then by the bytes actually received.
"""

from __future__ import annotations

import time

from phasematch.server.errors import ApiError, error_body
from phasematch.server.metrics import Metrics


class Guard:
    def __init__(self, app, metrics: Metrics, max_body_bytes: int):
        self.app = app
        self.metrics = metrics
        self.limit = int(max_body_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = 500
        limit = self.limit

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            declared = None
            for k, v in scope["headers"]:
                if k == b"content-length":
                    declared = v
                    break
            if declared is not None:
                try:
                    size = int(declared)
                except ValueError:
                    size = -1
                if size < 0 or size > limit:
                    await _refuse(send_status, 413 if size > limit else 400,
                                  "body_too_large" if size > limit else "bad_request",
                                  f"the body is larger than the limit of {limit} bytes"
                                  if size > limit else "the Content-Length header is invalid")
                    return
                await self.app(scope, receive, send_status)
                return

            received = 0

            async def counted():
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        raise ApiError(413, "body_too_large",
                                       f"the body is larger than the limit of {limit} bytes")
                return message

            await self.app(scope, counted, send_status)
        finally:
            self.metrics.observe_request(_route_label(scope), scope.get("method", ""), status,
                                         time.perf_counter() - t0)


def _route_label(scope) -> str:
    """The matched route's template (/v1/sessions/{session_id}), never the raw path: a
    bounded label. An included router's route knows its path without the prefix."""
    route = scope.get("route")
    if route is None:
        return "unmatched"
    path, params = scope["path"], scope.get("path_params") or {}
    if params:
        template = getattr(route, "path", "")
        try:
            concrete = template.format(**params)
        except (KeyError, IndexError, ValueError):
            return "unmatched"
        path = path[: len(path) - len(concrete)] + template if path.endswith(concrete) else "unmatched"
    return path


async def _refuse(send, status: int, code: str, detail: str) -> None:
    body = error_body(code, detail)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})
