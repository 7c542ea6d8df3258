"""Continuation tokens: a stream's state, signed, carried by the client.

    token = base64url(payload JSON) "." base64url(HMAC-SHA256(secret, payload)[:16])
    payload = {"v": 1, "b": bundle hash, "d": database, "c": source character,
               "i": target clip index, "f": next frame within that clip, "t": issued (unix s)}

Any worker or replica holding the same secret can continue the stream. A token is
refused (400 "bad_token") when its signature, encoding or fields are wrong, when it
was issued for another bundle, database or character, or when it is older than the TTL.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import math
import time
from dataclasses import dataclass

import orjson

from phasematch.server.errors import ApiError

VERSION = 1
MAC_BYTES = 16
MAX_TOKEN_CHARS = 1024
CLOCK_SKEW_S = 5.0


@dataclass(frozen=True)
class Continuation:
    bundle: str
    database: str
    character: str
    clip: int
    frame: float
    issued: float


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _parse(payload: bytes) -> Continuation:
    """The payload's fields, each of its own type; raises ValueError, KeyError, TypeError.

    Only this server signs payloads, but a key shared with an older or buggy issuer must not
    turn a token into a 500: an infinite clip index (OverflowError) or a NaN time (which no
    TTL comparison ever expires) are refused like any other malformed token."""
    d = json.loads(payload)
    if not isinstance(d, dict) or d.get("v") != VERSION:
        raise ValueError("version")
    strings = [d["b"], d["d"], d["c"]]
    clip, numbers = d["i"], [d["f"], d["t"]]
    if not all(isinstance(x, str) for x in strings):
        raise TypeError("a string field is not a string")
    if isinstance(clip, bool) or not isinstance(clip, int):
        raise TypeError("the clip index is not an integer")
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
               for x in numbers):
        raise ValueError("a number field is not a finite number")
    return Continuation(bundle=strings[0], database=strings[1], character=strings[2],
                        clip=clip, frame=float(numbers[0]), issued=float(numbers[1]))


def _bad(detail: str) -> ApiError:
    return ApiError(400, "bad_token", detail)


class TokenSigner:
    def __init__(self, secret: bytes, ttl_s: float):
        self._key = secret
        self.ttl_s = float(ttl_s)

    def _mac(self, payload: bytes) -> bytes:
        return hmac.digest(self._key, payload, hashlib.sha256)[:MAC_BYTES]  # (one-shot: C only)

    def issue(self, c: Continuation) -> str:
        payload = orjson.dumps({"v": VERSION, "b": c.bundle, "d": c.database, "c": c.character,
                                "i": c.clip, "f": round(c.frame, 4), "t": round(c.issued, 3)})
        return f"{_b64(payload)}.{_b64(self._mac(payload))}"

    def verify(self, token: str, *, bundle: str, database: str, character: str,
               now: float | None = None) -> Continuation:
        if not isinstance(token, str) or len(token) > MAX_TOKEN_CHARS or token.count(".") != 1:
            raise _bad("the continuation token is malformed")
        body, mac = token.split(".")
        try:
            payload, sig = _unb64(body), _unb64(mac)
        except (ValueError, TypeError):
            raise _bad("the continuation token is malformed") from None
        if not hmac.compare_digest(sig, self._mac(payload)):
            raise _bad("the continuation token has an invalid signature")
        try:
            c = _parse(payload)
        except (ValueError, KeyError, TypeError, RecursionError):
            raise _bad("the continuation token is malformed") from None
        now = time.time() if now is None else now
        if c.bundle != bundle:
            raise _bad("the continuation token was issued for another bundle; start a new stream")
        if c.database != database:
            raise _bad(f"the continuation token belongs to database {c.database!r}, "
                       f"not {database!r}")
        if c.character != character:
            raise _bad(f"the continuation token belongs to character {c.character!r}, "
                       f"not {character!r}")
        if now - c.issued > self.ttl_s or c.issued - now > CLOCK_SKEW_S:
            raise _bad(f"the continuation token has expired (lifetime {self.ttl_s:g} s)")
        return c
