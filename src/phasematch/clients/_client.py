"""`Client` (blocking) and `AsyncClient` (asyncio) over httpx, and their `Stream`s.

Both share everything but the sending: a call is described once (`_Call`: method, path,
body, how to parse the answer) by `_Base`, and each class only sends it, with the retries.

    with Client(base_url="http://127.0.0.1:8000") as client:
        answer = client.match(window, character="biped", database="dog", fps=30)
        stream = client.stream(character="biped", database="dog", fps=30)
        for frame in frames:                 # (J, 3) or (F, J, 3) per push
            segment = stream.push(frame)     # a MatchSegment when one is due, else None

Retries: a call that could not connect (refused, reset, connect timeout, the server closing
a kept-alive connection) or that got 503 is repeated up to `retries` more times, after
`backoff * 2**attempt` seconds (at most `max_backoff`, or the server's Retry-After if that
is shorter). Every call of the API is free of side effects, so repeating one is safe.
A read timeout is not repeated: it raises `Timeout`.

Authentication: `api_key="..."` sends `Authorization: Bearer <key>` with every request
(for a gateway or proxy in front of the server; the server itself does not ask for one).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Self
from urllib.parse import quote

import httpx
import numpy as np

from phasematch.clients import _bodies
from phasematch.clients._bodies import Payload
from phasematch.clients._exceptions import (
    ConnectionFailed,
    ProtocolError,
    Timeout,
    error_for_status,
)
from phasematch.clients._models import Databases, Embedding, Health, MatchResult
from phasematch.clients._streams import AsyncStream, Stream, StreamState

__all__ = ["AsyncClient", "Client"]

USER_AGENT = "phasematch-client/1"
MAX_RETRIES = 10


@dataclass(frozen=True)
class _Call:
    method: str
    path: str
    parse: Callable[[Any], Any]
    content: bytes | None = None
    content_type: str | None = None
    ok: frozenset[int] = frozenset({200})
    retry_503: bool = True


def _parse_health(data) -> Health:
    if not isinstance(data, dict):
        raise ProtocolError(f"GET /readyz answered {data!r}")
    if data.get("status") == "ready":
        return Health(ready=True, bundle=data.get("bundle"))
    return Health(ready=False, detail=data.get("detail"))


def _parse_motion(data) -> dict:
    if not isinstance(data, dict) or "positions" not in data:
        raise ProtocolError("the motion answer has no positions")
    arrays = ("positions", "phase", "frequency", "amplitude", "rotations", "translations")
    return {k: np.asarray(v, dtype=np.float32) if k in arrays and v is not None else v
            for k, v in data.items()}


class _Base:
    def __init__(self, *, base_url: str, timeout: float, retries: int, backoff: float,
                 max_backoff: float, api_key: str | None, payload: Payload,
                 headers: dict[str, str] | None):
        if payload not in _bodies.PAYLOADS:
            raise ValueError(f"payload must be one of {', '.join(_bodies.PAYLOADS)}, not {payload!r}")
        if not 0 <= retries <= MAX_RETRIES:
            raise ValueError(f"retries must be 0 to {MAX_RETRIES}, not {retries}")
        if not (timeout > 0 and backoff >= 0 and max_backoff >= 0):
            raise ValueError("timeout must be positive, backoff and max_backoff not negative")
        try:
            self.base_url = httpx.URL(base_url)
        except (httpx.InvalidURL, TypeError) as exc:
            raise ValueError(f"invalid base URL {base_url!r}: {exc}") from exc
        if self.base_url.scheme not in ("http", "https") or not self.base_url.host:
            raise ValueError(f"base URL must be http(s)://host[:port], not {base_url!r}")
        self.timeout, self.retries = float(timeout), int(retries)
        self.backoff, self.max_backoff = float(backoff), float(max_backoff)
        self.payload = payload
        self._headers = {"User-Agent": USER_AGENT, "Accept": "application/json", **(headers or {})}
        if api_key is not None:
            self._headers["Authorization"] = f"Bearer {api_key}"
        self._databases: Databases | None = None  # cached for the streams

    def __repr__(self) -> str:
        return f"{type(self).__name__}(base_url={str(self.base_url)!r})"

    def _timeout(self) -> httpx.Timeout:
        return httpx.Timeout(self.timeout, connect=min(self.timeout, 5.0))

    # ------------------------------------------------------------ calls

    def _match_call(self, positions, *, character: str, database: str, fps: float, joints=None,
                    continuation: str | None = None, start=None, frequency_scaling: bool = True,
                    k: int = 1, payload: Payload | None = None, tags=(), exclude_tags=(),
                    databases=(), footfall_sync: bool = True) -> _Call:
        options = _bodies.match_options(character=character, database=database, fps=fps,
                                        joints=joints, continuation=continuation, start=start,
                                        frequency_scaling=frequency_scaling, k=k, tags=tags,
                                        exclude_tags=exclude_tags, databases=databases,
                                        footfall_sync=footfall_sync)
        body, kind = _bodies.match_body(options, _bodies.as_positions(positions),
                                        payload or self.payload)
        return _Call("POST", "/v1/match", MatchResult.from_json, body, kind)

    def match_body(self, positions, **options) -> tuple[bytes, str]:
        """(body, Content-Type) that `match` sends for the same arguments, without the network."""
        call = self._match_call(positions, **options)
        return call.content, call.content_type

    def _embed_call(self, positions, *, character: str, fps: float, joints=None) -> _Call:
        fields = {"character": character, "fps": float(fps)}
        if joints is not None:
            fields["joints"] = list(joints)
        body = _bodies.encode_json(fields, _bodies.as_positions(positions))
        return _Call("POST", "/v1/embed", Embedding.from_json, body, _bodies.JSON_TYPE)

    def _databases_call(self) -> _Call:
        return _Call("GET", "/v1/databases", self._remember_databases)

    def _clips_call(self, database: str) -> _Call:
        return _Call("GET", f"/v1/databases/{quote(database, safe='')}/clips", dict)

    def _motion_call(self, database: str, clip: str | int, local: bool) -> _Call:
        path = (f"/v1/databases/{quote(database, safe='')}/clips/{quote(str(clip), safe='')}"
                f"/motion?local={'true' if local else 'false'}")
        return _Call("GET", path, _parse_motion)

    def _health_call(self) -> _Call:
        return _Call("GET", "/readyz", _parse_health, ok=frozenset({200, 503}), retry_503=False)

    def _remember_databases(self, data) -> Databases:
        self._databases = Databases.from_json(data)
        return self._databases

    # ------------------------------------------------------------ sending

    def _request_args(self, call: _Call) -> dict:
        headers = {"Content-Type": call.content_type} if call.content_type else None
        return {"method": call.method, "url": call.path, "content": call.content, "headers": headers}

    def _failure(self, call: _Call, exc: httpx.HTTPError, attempt: int) -> tuple[bool, Exception]:
        """(retry?, the SDK's exception) for an httpx exception."""
        where = f"{call.method} {self.base_url.join(call.path)}"
        if isinstance(exc, httpx.TimeoutException) and not isinstance(exc, httpx.ConnectTimeout):
            return False, Timeout(f"{where}: no answer within {self.timeout:g} s ({type(exc).__name__})")
        retry = isinstance(exc, (httpx.NetworkError, httpx.RemoteProtocolError, httpx.ConnectTimeout))
        tries = f" after {attempt + 1} attempt(s)" if attempt else ""
        return (retry and attempt < self.retries,
                ConnectionFailed(f"{where}: {type(exc).__name__}: {exc}{tries}"))

    def _delay(self, attempt: int, response: httpx.Response | None = None) -> float:
        delay = min(self.backoff * 2 ** attempt, self.max_backoff)
        after = response.headers.get("retry-after") if response is not None else None
        if after is not None:
            try:
                delay = min(max(float(after), 0.0), self.max_backoff)
            except ValueError:
                pass
        return delay

    def _should_retry(self, call: _Call, response: httpx.Response, attempt: int) -> bool:
        return response.status_code == 503 and call.retry_503 and attempt < self.retries

    def _finish(self, call: _Call, response: httpx.Response):
        try:
            data = _bodies.decode_json(response.content)
        except ValueError as exc:
            data = exc
        if response.status_code in call.ok:
            if isinstance(data, ValueError):
                raise ProtocolError(f"{call.method} {call.path} answered {response.status_code} "
                                    f"with a body that is not JSON") from data
            return call.parse(data)
        raise error_for_status(response.status_code, data)


class Client(_Base):
    """A blocking client of one phasematch server (keeps its connections alive; close it,
    or use it as a context manager)."""

    def __init__(self, *, base_url: str = "http://127.0.0.1:8000", timeout: float = 10.0,
                 retries: int = 2, backoff: float = 0.1, max_backoff: float = 2.0,
                 api_key: str | None = None, payload: Payload = "json",
                 headers: dict[str, str] | None = None, max_connections: int = 10,
                 transport: httpx.BaseTransport | None = None):
        super().__init__(base_url=base_url, timeout=timeout, retries=retries, backoff=backoff,
                         max_backoff=max_backoff, api_key=api_key, payload=payload, headers=headers)
        self._http = httpx.Client(base_url=self.base_url, timeout=self._timeout(),
                                  headers=self._headers, transport=transport,
                                  limits=httpx.Limits(max_connections=max_connections,
                                                      max_keepalive_connections=max_connections))

    def _send(self, call: _Call):
        attempt = 0
        while True:
            try:
                response = self._http.request(**self._request_args(call))
            except httpx.HTTPError as exc:
                retry, error = self._failure(call, exc, attempt)
                if not retry:
                    raise error from exc
                time.sleep(self._delay(attempt))
                attempt += 1
                continue
            if self._should_retry(call, response, attempt):
                time.sleep(self._delay(attempt, response))
                attempt += 1
                continue
            return self._finish(call, response)

    def post(self, path: str, body: bytes, content_type: str):
        """POST a body as it is (`match_body`'s): the answer's JSON, unparsed."""
        return self._send(_Call("POST", path, lambda data: data, body, content_type))

    def match(self, positions, *, character: str, database: str, fps: float, joints=None,
              continuation: str | None = None, start: tuple[int | str, float] | None = None,
              frequency_scaling: bool = True, k: int = 1, payload: Payload | None = None,
              tags=(), exclude_tags=(), databases=(), footfall_sync: bool = True) -> MatchResult:
        """A window of the source character (F, J, 3; the last frame is now; at least one
        second) -> what the target database plays next. `start` = (clip, frame) playing now,
        or the previous answer's `continuation`.  `tags`: the segment starts on a frame
        carrying all of them, `exclude_tags`: none of them; `databases`: more target
        databases searched (the answer's `database` says which one it came from);
        `footfall_sync=False`: the manifold phase as it is, frames at one uniform rate,
        not searched nor warped into step."""
        return self._send(self._match_call(
            positions, character=character, database=database, fps=fps, joints=joints,
            continuation=continuation, start=start, frequency_scaling=frequency_scaling, k=k,
            payload=payload, tags=tags, exclude_tags=exclude_tags, databases=databases,
            footfall_sync=footfall_sync))

    def embed(self, positions, *, character: str, fps: float, joints=None) -> Embedding:
        """A window of a character -> its phase, frequency, code and manifold point."""
        return self._send(self._embed_call(positions, character=character, fps=fps, joints=joints))

    def databases(self) -> Databases:
        """The characters and target databases of the bundle being served."""
        return self._send(self._databases_call())

    def known_databases(self) -> Databases:
        """databases(), asked once: the streams' characters and windows."""
        return self._databases or self.databases()

    def health(self) -> Health:
        """Readiness (GET /readyz); not ready is an answer, not an exception."""
        return self._send(self._health_call())

    def clips(self, database: str) -> dict:
        """A database's skeleton and clip table (GET /v1/databases/{database}/clips), as JSON."""
        return self._send(self._clips_call(database))

    def motion(self, database: str, clip: str | int, *, local: bool = False) -> dict:
        """A clip's motion (the JSON answer; its arrays as float32 numpy arrays): `positions`
        (F, J, 3) global, `phase`, `frequency`, `amplitude`, and with `local` the
        `rotations` and `translations` of every joint."""
        return self._send(self._motion_call(database, clip, local))

    def stream(self, *, character: str, database: str, fps: float, joints=None,
               frequency_scaling: bool = True, payload: Payload | None = None,
               window: int | None = None, tags=(), exclude_tags=(), databases=(),
               footfall_sync: bool = True) -> Stream:
        """A stream of source frames that asks for the next segment when one is due (tags,
        exclude_tags, databases and footfall_sync: as `match`'s, for every segment)."""
        return Stream(self, StreamState(character=character, database=database, fps=fps,
                                        joints=joints, frequency_scaling=frequency_scaling,
                                        payload=payload, window=window, tags=tuple(tags),
                                        exclude_tags=tuple(exclude_tags),
                                        databases=tuple(databases), footfall_sync=footfall_sync))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncClient(_Base):
    """The asyncio client: the same calls as `Client`, awaited. One instance keeps its
    connections alive across tasks (`max_connections` of them); `aclose` it or use
    `async with`."""

    def __init__(self, *, base_url: str = "http://127.0.0.1:8000", timeout: float = 10.0,
                 retries: int = 2, backoff: float = 0.1, max_backoff: float = 2.0,
                 api_key: str | None = None, payload: Payload = "json",
                 headers: dict[str, str] | None = None, max_connections: int = 10,
                 transport: httpx.AsyncBaseTransport | None = None):
        super().__init__(base_url=base_url, timeout=timeout, retries=retries, backoff=backoff,
                         max_backoff=max_backoff, api_key=api_key, payload=payload, headers=headers)
        self._http = httpx.AsyncClient(base_url=self.base_url, timeout=self._timeout(),
                                       headers=self._headers, transport=transport,
                                       limits=httpx.Limits(max_connections=max_connections,
                                                           max_keepalive_connections=max_connections))

    async def _send(self, call: _Call):
        attempt = 0
        while True:
            try:
                response = await self._http.request(**self._request_args(call))
            except httpx.HTTPError as exc:
                retry, error = self._failure(call, exc, attempt)
                if not retry:
                    raise error from exc
                await asyncio.sleep(self._delay(attempt))
                attempt += 1
                continue
            if self._should_retry(call, response, attempt):
                await asyncio.sleep(self._delay(attempt, response))
                attempt += 1
                continue
            return self._finish(call, response)

    async def match(self, positions, *, character: str, database: str, fps: float, joints=None,
                    continuation: str | None = None, start: tuple[int | str, float] | None = None,
                    frequency_scaling: bool = True, k: int = 1, payload: Payload | None = None,
                    tags=(), exclude_tags=(), databases=(), footfall_sync: bool = True
                    ) -> MatchResult:
        """See `Client.match`."""
        return await self._send(self._match_call(
            positions, character=character, database=database, fps=fps, joints=joints,
            continuation=continuation, start=start, frequency_scaling=frequency_scaling, k=k,
            payload=payload, tags=tags, exclude_tags=exclude_tags, databases=databases,
            footfall_sync=footfall_sync))

    async def embed(self, positions, *, character: str, fps: float, joints=None) -> Embedding:
        return await self._send(self._embed_call(positions, character=character, fps=fps,
                                                 joints=joints))

    async def databases(self) -> Databases:
        return await self._send(self._databases_call())

    async def known_databases(self) -> Databases:
        return self._databases or await self.databases()

    async def health(self) -> Health:
        return await self._send(self._health_call())

    def stream(self, *, character: str, database: str, fps: float, joints=None,
               frequency_scaling: bool = True, payload: Payload | None = None,
               window: int | None = None, tags=(), exclude_tags=(),
               databases=(), footfall_sync: bool = True) -> AsyncStream:
        return AsyncStream(self, StreamState(character=character, database=database, fps=fps,
                                             joints=joints, frequency_scaling=frequency_scaling,
                                             payload=payload, window=window, tags=tuple(tags),
                                             exclude_tags=tuple(exclude_tags),
                                             databases=tuple(databases),
                                             footfall_sync=footfall_sync))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()
