"""Request bodies, built without the network (so their cost can be timed alone).

JSON: `{"character", "database", "fps", "positions": [[[x, y, z], ...], ...], ...}`.

Binary (`Content-Type: application/octet-stream`): `phasematch.wire`'s match body, the
codec the server reads it with (numpy only: the SDK imports neither the server nor
onnxruntime).
"""

from __future__ import annotations

import json
from typing import Literal

import numpy as np

from phasematch.wire import MEDIA_TYPE, encode_match

__all__ = [
    "JSON_TYPE",
    "Payload",
    "as_positions",
    "decode_json",
    "encode_json",
    "match_body",
    "match_options",
]

JSON_TYPE = "application/json"
_COMPACT = (",", ":")

Payload = Literal["json", "binary"]
PAYLOADS = ("json", "binary")


def as_positions(positions) -> np.ndarray:
    """(F, J, 3) global positions as a float array (a single (J, 3) pose becomes one frame)."""
    arr = np.asarray(positions, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"positions must be frames x joints x 3, got shape {arr.shape}")
    return arr


def match_options(*, character: str, database: str, fps: float, joints=None,
                  continuation: str | None = None, start: tuple[int | str, float] | None = None,
                  frequency_scaling: bool = True, k: int = 1, tags=(), exclude_tags=(),
                  databases=(), footfall_sync: bool = True) -> dict:
    """The fields of a match request but the positions (None-valued and empty ones left
    out)."""
    opts = {"character": character, "database": database, "fps": float(fps),
            "frequency_scaling": bool(frequency_scaling), "k": int(k)}
    for name, values in (("tags", tags), ("exclude_tags", exclude_tags),
                         ("databases", databases)):
        if values:
            if isinstance(values, str):
                raise TypeError(f"{name} is a list of names, got the string {values!r}")
            opts[name] = [str(v) for v in values]
    if not footfall_sync:
        opts["footfall_sync"] = False
    if joints is not None:
        opts["joints"] = list(joints)
    if continuation is not None:
        opts["continuation"] = continuation
    if start is not None:
        clip, frame = start
        opts["start"] = {"clip": clip, "frame": float(frame)}
    return opts


def encode_json(fields: dict, positions: np.ndarray) -> bytes:
    return json.dumps({**fields, "positions": positions.tolist()}, separators=_COMPACT).encode()


def match_body(options: dict, positions: np.ndarray, payload: Payload) -> tuple[bytes, str]:
    """(body, content type) of a match request."""
    if payload == "json":
        return encode_json(options, positions), JSON_TYPE
    if payload == "binary":
        return encode_match(options, positions), MEDIA_TYPE
    raise ValueError(f"payload must be one of {', '.join(PAYLOADS)}, not {payload!r}")


def decode_json(content: bytes):
    return json.loads(content)
