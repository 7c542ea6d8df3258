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
            d = json.loads(payload)
            c = Continuation(bundle=str(d["b"]), database=str(d["d"]), character=str(d["c"]),
                             clip=int(d["i"]), frame=float(d["f"]), issued=float(d["t"]))
            if d.get("v") != VERSION:
                raise ValueError("version")
        except (ValueError, KeyError, TypeError):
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
