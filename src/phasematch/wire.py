"""The binary match body (`Content-Type: application/octet-stream`):

    offset 0   4 bytes   magic b"PMB1"
    offset 4   uint32 LE n, the header length
    offset 8   n bytes   UTF-8 JSON header: the fields of a JSON match request except
                         `positions`, plus "frames" and "joint_count"
    offset 8+n frames * joint_count * 3 float32 little-endian global positions,
               frame-major (frame, joint, xyz), the last frame is now

`encode_match(header, positions)` builds one (used by the tests, benchmark and clients).

The binary motion answer (GET /v1/databases/{database}/clips/{clip}/motion):

    offset 0   4 bytes   magic b"PMM1"
    offset 4   uint32 LE n, the header length (a multiple of 4: the JSON is padded with spaces)
    offset 8   n bytes   UTF-8 JSON header: the JSON answer's fields but its arrays, plus
                         "arrays": [{"name", "shape"}, ...] in the order they follow
    offset 8+n each array as float32 little-endian, C order, one after the other

`encode_motion(header, arrays)` writes one, `decode_motion(body)` reads one.
"""

# The one codec of both bodies, for the server and the SDK alike: numpy, json and struct
# only (no server, no onnxruntime), so the SDK that imports it stays light. The server
# validates a match header with its own schema (routes.match.decode_binary: split_match,
# then match_positions); decode_match reads one with plain JSON.

from __future__ import annotations

import json
import struct

import numpy as np

MAGIC = b"PMB1"
MOTION_MAGIC = b"PMM1"
MEDIA_TYPE = "application/octet-stream"
_PREFIX = struct.Struct("<4sI")
_COMPACT = (",", ":")


class WireError(ValueError):
    """A binary body that does not follow its layout; the message says where."""


def encode_match(header: dict, positions) -> bytes:
    pos = np.ascontiguousarray(positions, dtype="<f4")
    head = dict(header, frames=int(pos.shape[0]), joint_count=int(pos.shape[1]))
    text = json.dumps(head, separators=_COMPACT).encode()
    return _PREFIX.pack(MAGIC, len(text)) + text + pos.tobytes()


def split_match(body: bytes) -> tuple[bytes, memoryview]:
    """A match body's JSON header (bytes, not parsed) and its position bytes."""
    if len(body) < _PREFIX.size:
        raise WireError(f"the binary body is {len(body)} bytes, shorter than its 8-byte prefix")
    magic, n = _PREFIX.unpack_from(body)
    if magic != MAGIC:
        raise WireError("the binary body does not start with b'PMB1'")
    if n > len(body) - _PREFIX.size:
        raise WireError(f"the header length {n} runs past the end of the body")
    return body[_PREFIX.size:_PREFIX.size + n], memoryview(body)[_PREFIX.size + n:]


def match_positions(data: memoryview, frames: int, joint_count: int) -> np.ndarray:
    """The position bytes of a match body -> (frames, joint_count, 3) float64."""
    want = frames * joint_count * 3 * 4
    if len(data) != want:
        raise WireError(f"expected {want} bytes of float32 positions for {frames} frames x "
                        f"{joint_count} joints x 3, got {len(data)}")
    # float64 now: the header's length leaves the floats unaligned, which slows every numpy
    # pass over them, and the engine computes in float64 anyway
    with np.errstate(invalid="ignore"):  # signalling NaNs: refused later as not finite
        positions = np.frombuffer(data, dtype="<f4").astype(np.float64)
    return positions.reshape(frames, joint_count, 3)


def decode_match(body: bytes) -> tuple[dict, np.ndarray]:
    """The header (plain JSON) and the positions of a match body; WireError if malformed."""
    head, data = split_match(body)
    try:
        header = json.loads(head)
    except (ValueError, RecursionError) as exc:
        raise WireError(f"the header is not JSON ({exc})") from None
    counts = [header.get(k) if isinstance(header, dict) else None
              for k in ("frames", "joint_count")]
    if not all(type(c) is int and c >= 0 for c in counts):
        raise WireError("the header is not a JSON object with integer frames and joint_count")
    return header, match_positions(data, *counts)


def encode_motion(header: dict, arrays: dict[str, np.ndarray]) -> bytes:
    blocks = {k: np.ascontiguousarray(v, dtype="<f4") for k, v in arrays.items()}
    head = dict(header, arrays=[{"name": k, "shape": list(v.shape)} for k, v in blocks.items()])
    text = json.dumps(head, separators=_COMPACT).encode()
    # padded so every array starts 4-byte aligned: a browser's Float32Array can view the
    # response's ArrayBuffer in place (it refuses unaligned offsets)
    text += b" " * (-len(text) % 4)
    data = b"".join(b.tobytes() for b in blocks.values())
    return _PREFIX.pack(MOTION_MAGIC, len(text)) + text + data


def decode_motion(body: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The header and the arrays of a binary motion answer; WireError (a ValueError) if
    malformed."""
    if len(body) < _PREFIX.size or body[:4] != MOTION_MAGIC:
        raise WireError("not a binary motion answer (no b'PMM1' prefix)")
    _, n = _PREFIX.unpack_from(body)
    header = json.loads(body[_PREFIX.size:_PREFIX.size + n])
    offset, arrays = _PREFIX.size + n, {}
    for entry in header.pop("arrays"):
        count = int(np.prod(entry["shape"]))
        if offset + 4 * count > len(body):
            raise WireError(f"array {entry['name']!r} runs past the end of the body")
        arrays[entry["name"]] = np.frombuffer(body, "<f4", count, offset).reshape(entry["shape"])
        offset += 4 * count
    if offset != len(body):
        raise WireError(f"{len(body) - offset} bytes after the last array")
    return header, arrays


__all__ = ["MAGIC", "MEDIA_TYPE", "MOTION_MAGIC", "WireError", "decode_match", "decode_motion",
           "encode_match", "encode_motion", "match_positions", "split_match"]
