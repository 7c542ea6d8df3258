"""Everything the SDK raises, one hierarchy:

    PhasematchError                 base: catch this to catch them all
     ├── ConnectionFailed           the server could not be reached (refused, DNS, reset),
     │                              after the retries
     ├── Timeout                    no answer within the client's timeout
     ├── ProtocolError              an answer the SDK does not understand (not the API's JSON)
     └── ApiError                   the server answered with an error status;
          │                         `.status`, `.error` (code) and `.detail` (sentence)
          ├── BadRequest            4xx: the request is wrong, retrying will not help
          └── ServerError           5xx
               └── NotReady         503: no bundle loaded yet (after the retries)

httpx's exceptions never leave the SDK: each is mapped here and chained (`raise ... from exc`).
Arguments the SDK can check before sending (a positions array of the wrong shape, an unknown
payload kind) raise the builtin `ValueError`.
"""

from __future__ import annotations

__all__ = [
    "ApiError",
    "BadRequest",
    "ConnectionFailed",
    "NotReady",
    "PhasematchError",
    "ProtocolError",
    "ServerError",
    "Timeout",
]


class PhasematchError(Exception):
    """Base of every exception of `phasematch.clients`."""


class ConnectionFailed(PhasematchError):
    """The server could not be reached (after the retries)."""


class Timeout(PhasematchError):
    """The server did not answer within the timeout."""


class ProtocolError(PhasematchError):
    """The server's answer is not what the API promises (not JSON, missing fields)."""


class ApiError(PhasematchError):
    """The server answered `status` with `{"error": code, "detail": sentence}`."""

    def __init__(self, status: int, error: str, detail: str):
        super().__init__(f"{status} {error}: {detail}")
        self.status = status
        self.error = error
        self.detail = detail


class BadRequest(ApiError):
    """4xx: the request was refused (unknown database, bad shape, bad token, ...)."""


class ServerError(ApiError):
    """5xx: the server failed."""


class NotReady(ServerError):
    """503: the server is up but not ready (no bundle loaded), still so after the retries."""


def error_for_status(status: int, body: object) -> ApiError:
    """The exception of an error answer; `body` is its parsed JSON (or anything else)."""
    error = detail = None
    if isinstance(body, dict):
        error, detail = body.get("error"), body.get("detail")
    error = str(error) if error is not None else f"http_{status}"
    detail = str(detail) if detail is not None else f"the server answered HTTP {status}"
    if status == 503:
        return NotReady(status, error, detail)
    if status >= 500:
        return ServerError(status, error, detail)
    return BadRequest(status, error, detail)
