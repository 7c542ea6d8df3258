"""The binary match body (`Content-Type: application/octet-stream`):

    offset 0   4 bytes   magic b"PMB1"
    offset 4   uint32 LE n, the header length
    offset 8   n bytes   UTF-8 JSON header: the fields of a JSON match request except
                         `positions`, plus "frames" and "joint_count"
    offset 8+n frames * joint_count * 3 float32 little-endian global positions,
               frame-major (frame, joint, xyz), the last frame is now

`encode_match(header, positions)` builds one (used by the tests, benchmark and clients).
"""

from __future__ import annotations

import json
import struct

import numpy as np
from pydantic import ValidationError

from phasematch.server.errors import ApiError, validation_detail
from phasematch.server.schemas import BinaryHeader

MAGIC = b"PMB1"
MEDIA_TYPE = "application/octet-stream"
_PREFIX = struct.Struct("<4sI")


def encode_match(header: dict, positions) -> bytes:
    pos = np.ascontiguousarray(positions, dtype="<f4")
    head = dict(header, frames=int(pos.shape[0]), joint_count=int(pos.shape[1]))
    text = json.dumps(head, separators=(",", ":")).encode()
    return _PREFIX.pack(MAGIC, len(text)) + text + pos.tobytes()


def decode_match(body: bytes) -> tuple[BinaryHeader, np.ndarray]:
    if len(body) < _PREFIX.size:
        raise ApiError(400, "bad_binary", f"the binary body is {len(body)} bytes, shorter than "
                       "its 8-byte prefix")
    magic, n = _PREFIX.unpack_from(body)
    if magic != MAGIC:
        raise ApiError(400, "bad_binary", "the binary body does not start with b'PMB1'")
    if n > len(body) - _PREFIX.size:
        raise ApiError(400, "bad_binary", f"the header length {n} runs past the end of the body")
    try:
        header = BinaryHeader.model_validate_json(body[_PREFIX.size:_PREFIX.size + n])
    except ValidationError as exc:
        raise ApiError(422, "invalid_request", "header: " + validation_detail(exc.errors())) from None
    data = memoryview(body)[_PREFIX.size + n:]
    want = header.frames * header.joint_count * 3 * 4
    if len(data) != want:
        raise ApiError(400, "bad_binary", f"expected {want} bytes of float32 positions for "
                       f"{header.frames} frames x {header.joint_count} joints x 3, got {len(data)}")
    # float64 now: the header's length leaves the floats unaligned, which slows every numpy
    # pass over them, and the engine computes in float64 anyway
    with np.errstate(invalid="ignore"):  # signalling NaNs: refused later as not finite
        positions = np.frombuffer(data, dtype="<f4").astype(np.float64)
    return header, positions.reshape(header.frames, header.joint_count, 3)
