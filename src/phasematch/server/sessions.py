"""Server-side streams (`POST /v1/sessions`): the continuation kept by the server.

A session remembers where the target's last segment ended, so a client sends only
`session` with each window instead of carrying the signed token. Sessions live in
the memory of the worker process that created them: with several workers or
replicas, use the continuation token (any process can verify it) or route a
session's requests to one process. Each session expires `ttl_s` after its last
use; at most `max_sessions` live at once (expired ones are dropped first).
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from phasematch.server.errors import ApiError


@dataclass
class Session:
    id: str
    character: str
    database: str
    bundle: str  # the bundle its position refers to
    clip: int | None = None  # target clip and frame where the next segment starts
    frame: float | None = None
    used: float = 0.0  # monotonic time of the last use


class SessionStore:
    def __init__(self, ttl_s: float, max_sessions: int):
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self._sessions: OrderedDict[str, Session] = OrderedDict()  # least recently used first
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            self._expire(time.monotonic())
            return len(self._sessions)

    def _expire(self, now: float) -> None:
        while self._sessions:
            oldest = next(iter(self._sessions.values()))
            if now - oldest.used <= self.ttl_s:
                break
            self._sessions.popitem(last=False)

    def create(self, character: str, database: str, bundle: str) -> Session:
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            if len(self._sessions) >= self.max_sessions:
                raise ApiError(429, "too_many_sessions", f"{self.max_sessions} sessions are open "
                               f"(PHASEMATCH_MAX_SESSIONS); close one or wait {self.ttl_s:g} s "
                               "for idle ones to expire")
            session = Session(secrets.token_urlsafe(16), character, database, bundle, used=now)
            self._sessions[session.id] = session
            return session

    def get(self, session_id: str, *, character: str, database: str) -> Session:
        """The live session (its expiry restarts), or 404; 400 when the request's character
        or database is not the session's."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            session = self._sessions.get(session_id)
            if session is None:
                raise ApiError(404, "unknown_session", "no such session on this server (it expired "
                               f"after {self.ttl_s:g} s idle, was closed, or lives on another worker)")
            if (session.character, session.database) != (character, database):
                raise ApiError(400, "session_mismatch", f"session streams {session.character!r} "
                               f"onto {session.database!r}, not {character!r} onto {database!r}")
            session.used = now
            self._sessions.move_to_end(session_id)
            return session

    def close(self, session_id: str) -> bool:
        with self._lock:
            return self._sessions.pop(session_id, None) is not None
