"""Clients of the phasematch server: SDK, replay, load tester.

The SDK's public surface is what this module re-exports (its `__all__`, checked by a test):
`Client` / `AsyncClient` and their `Stream` / `AsyncStream`, the typed answers, and one
exception hierarchy rooted at `PhasematchError` (drawn in `_exceptions`). The names are
loaded on first use (PEP 562), so `phasematch.clients.replay` and the command line do not
pay for httpx; the SDK itself loads httpx and numpy only: never torch, never the server.

`replay`, `remote` and `loadtest` are the command-line tools built on it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from phasematch.clients._client import AsyncClient, Client
    from phasematch.clients._exceptions import (
        ApiError,
        BadRequest,
        ConnectionFailed,
        NotReady,
        PhasematchError,
        ProtocolError,
        ServerError,
        Timeout,
    )
    from phasematch.clients._models import (
        CharacterInfo,
        Cost,
        DatabaseInfo,
        Databases,
        Embedding,
        Health,
        MatchResult,
        MatchSegment,
        Query,
    )
    from phasematch.clients._streams import AsyncStream, Stream

_SOURCES = {
    "phasematch.clients._client": ["AsyncClient", "Client"],
    "phasematch.clients._streams": ["AsyncStream", "Stream"],
    "phasematch.clients._exceptions": ["ApiError", "BadRequest", "ConnectionFailed", "NotReady",
                                       "PhasematchError", "ProtocolError", "ServerError", "Timeout"],
    "phasematch.clients._models": ["CharacterInfo", "Cost", "DatabaseInfo", "Databases",
                                   "Embedding", "Health", "MatchResult", "MatchSegment", "Query"],
}
_WHERE = {name: module for module, names in _SOURCES.items() for name in names}

__all__ = [
    "ApiError",
    "AsyncClient",
    "AsyncStream",
    "BadRequest",
    "CharacterInfo",
    "Client",
    "ConnectionFailed",
    "Cost",
    "DatabaseInfo",
    "Databases",
    "Embedding",
    "Health",
    "MatchResult",
    "MatchSegment",
    "NotReady",
    "PhasematchError",
    "ProtocolError",
    "Query",
    "ServerError",
    "Stream",
    "Timeout",
]


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
