"""Streams: source frames pushed in, the next segment out when the one playing runs out."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from phasematch.clients._bodies import Payload
from phasematch.clients._exceptions import BadRequest
from phasematch.clients._models import Databases, MatchResult, MatchSegment

__all__ = ["AsyncStream", "Stream"]

@dataclass
class StreamState:
    """The bookkeeping of a stream, apart from sending: the last frames, the segment playing,
    the token. One output frame is played per source frame pushed."""

    character: str
    database: str
    fps: float
    joints: Any = None
    frequency_scaling: bool = True
    payload: Payload | None = None
    tags: tuple[str, ...] = ()
    exclude_tags: tuple[str, ...] = ()
    databases: tuple[str, ...] = ()  # more target databases searched (beside `database`)
    footfall_sync: bool = True
    window: int | None = None  # the character's window (frames at its own fps)
    character_fps: float | None = None
    continuation: str | None = None
    result: MatchResult | None = None
    segment_start: int | None = None  # source frame at which the current segment started
    frames_pushed: int = 0
    segments: int = 0
    _buffer: np.ndarray | None = field(default=None, repr=False)

    def needs_window(self) -> bool:
        return self.window is None or self.character_fps is None

    def learn(self, info: Databases) -> None:
        try:
            ch = info.characters[self.character]
        except KeyError:
            raise BadRequest(422, "unknown_character", f"unknown character {self.character!r}; "
                             f"known: {', '.join(info.characters)}") from None
        self.window = self.window or ch.window
        self.character_fps = ch.fps

    @property
    def keep(self) -> int:
        """Frames sent per query: the window plus two (central differences at its edges)."""
        return math.ceil((self.window + 1) * self.fps / self.character_fps - 1e-9) + 1

    @property
    def segment(self) -> MatchSegment | None:
        return self.result.best if self.result is not None else None

    def add(self, frames) -> np.ndarray | None:
        """Append frames; the query window when due (at a stream's start, the frames so far:
        the server completes the second before them)."""
        arr = np.asarray(frames, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(f"push frames x joints x 3 (or one joints x 3 pose), got {arr.shape}")
        if not len(arr):
            return None
        if self._buffer is not None and self._buffer.shape[1] != arr.shape[1]:
            raise ValueError(f"{arr.shape[1]} joints pushed, the stream has {self._buffer.shape[1]}")
        keep = self.keep
        buf = arr if self._buffer is None else np.concatenate([self._buffer, arr])
        self._buffer = buf[-keep:]
        self.frames_pushed += len(arr)
        now = self.frames_pushed - 1
        seg = self.segment
        if seg is not None and now < self.segment_start + len(seg.frames):
            return None
        return self._buffer

    def options(self, continuation: str | None) -> dict:
        return dict(character=self.character, database=self.database, fps=self.fps,
                    joints=self.joints, continuation=continuation,
                    frequency_scaling=self.frequency_scaling, payload=self.payload,
                    tags=self.tags, exclude_tags=self.exclude_tags, databases=self.databases,
                    footfall_sync=self.footfall_sync)

    def accept(self, result: MatchResult) -> MatchSegment:
        self.result, self.continuation = result, result.continuation
        if self.databases and result.best.database:  # the token continues where it played
            searched = dict.fromkeys((self.database, *self.databases))
            self.database = result.best.database
            self.databases = tuple(d for d in searched if d != self.database)
        self.segment_start = self.frames_pushed - 1
        self.segments += 1
        return result.best


def _stale_token(exc: BadRequest, token: str | None) -> bool:
    return token is not None and exc.error == "bad_token"


class Stream:
    """Feeds source frames and hands back the next segment when the current one has run out.

    `push(frames)` appends (F, J, 3) frames (or one (J, 3) pose); one output frame plays per
    source frame. When the segment playing has no frames left for the newest frame, it sends
    the last second (ending at the newest frame) with the previous answer's continuation
    token and returns the new `MatchSegment`, else None. Pushing many frames at once skips
    the segments that would have played in between: only the newest is asked for. A token
    the server refuses (expired, another bundle) is dropped and the window sent again
    without it, once.
    """

    def __init__(self, client, state: StreamState):  # (a Client, which creates it)
        self._client, self._state = client, state

    def __getattr__(self, name):  # continuation, result, segment, segment_start, frames_pushed, ...
        if name.startswith("_"):  # private and dunder names: not the state's
            raise AttributeError(name)
        return getattr(self._state, name)

    def push(self, frames) -> MatchSegment | None:
        s = self._state
        if s.needs_window():
            s.learn(self._client.known_databases())
        window = s.add(frames)
        if window is None:
            return None
        try:
            result = self._client.match(window, **s.options(s.continuation))
        except BadRequest as exc:
            if not _stale_token(exc, s.continuation):
                raise
            result = self._client.match(window, **s.options(None))
        return s.accept(result)


class AsyncStream:
    """`Stream` for the `AsyncClient`: `await stream.push(frames)`."""

    def __init__(self, client, state: StreamState):  # (an AsyncClient)
        self._client, self._state = client, state

    def __getattr__(self, name):
        if name.startswith("_"):  # private and dunder names: not the state's
            raise AttributeError(name)
        return getattr(self._state, name)

    async def push(self, frames) -> MatchSegment | None:
        s = self._state
        if s.needs_window():
            s.learn(await self._client.known_databases())
        window = s.add(frames)
        if window is None:
            return None
        try:
            result = await self._client.match(window, **s.options(s.continuation))
        except BadRequest as exc:
            if not _stale_token(exc, s.continuation):
                raise
            result = await self._client.match(window, **s.options(None))
        return s.accept(result)
