"""The OpenAPI document, made to tell the truth about what the server refuses.

Two passes over FastAPI's generated document, each applied to every operation (routes
added later get them too):

- `declare_errors`: every 4xx/5xx body is the `Error` shape `{error, detail}` (FastAPI
  declares its own `HTTPValidationError`, which this server never sends); an operation with
  a body also lists 400 (a malformed opaque value: the binary body, a continuation token,
  a Content-Length), 413 (larger than PHASEMATCH_MAX_BODY_BYTES, refused by the Guard
  middleware) and 422 (a value the schema rules out).
- `declare_bundle`: with a bundle loaded (the live /openapi.json), what the server checks
  against it becomes schema: characters and databases as enums; per character its fps
  range, its joint count and names (any number of frames: a short window is completed);
  per database its clip names and
  indices and each clip's frame range for `start`, and the tags `tags` and `exclude_tags`
  may name (its own; with `databases`, any searched database's); `databases` as an enum,
  never with a session, nor with a start or continuation where the pose term is unbounded;
  `k` up to PHASEMATCH_MAX_K; the coordinate bound. docs/openapi.json, exported without a
  bundle, has none of these.

What no schema can state stays a 400: whether a continuation token's signature is right,
whether a binary body's bytes are well formed, which session ids are live (404). Two 422s
depend on the frames, not on the names: tags that no frame carries together (no_candidate),
and, with `databases`, a tag that only a database the request does not search has
(unknown_tag). Everything else a schema-valid request can be refused for is declared here.
"""

from __future__ import annotations

import copy

from phasematch.server.schemas import MAX_FRAMES
from phasematch.server.service import MAX_ABS_POSITION

ERROR_REF = {"$ref": "#/components/schemas/Error"}
ERROR_SCHEMA = {
    "title": "Error",
    "type": "object",
    "description": "Every refusal: a stable code and one sentence for people.",
    "required": ["error", "detail"],
    "properties": {"error": {"type": "string", "description": "stable code, e.g. bad_shape"},
                   "detail": {"type": "string", "description": "what is wrong, in one sentence"}},
}
BODY_ERRORS = {
    400: "malformed: the binary body, a continuation token or Content-Length",
    413: "body larger than the server's limit (PHASEMATCH_MAX_BODY_BYTES)",
    422: "invalid request: a value the schema rules out",
}
FASTAPI_ERRORS = ("HTTPValidationError", "ValidationError")


def declare_errors(schema: dict) -> dict:
    """Every error response as `Error`; 400/413/422 on every operation with a body."""
    schema.setdefault("components", {}).setdefault("schemas", {})["Error"] = ERROR_SCHEMA
    for item in schema.get("paths", {}).values():
        for op in item.values():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            if "requestBody" in op:
                for status, description in BODY_ERRORS.items():
                    responses.setdefault(str(status), {"description": description})
            for status, response in responses.items():
                if status[0] in "45":
                    response["content"] = {"application/json": {"schema": ERROR_REF}}
    components = schema["components"]["schemas"]
    for name in FASTAPI_ERRORS:
        components.pop(name, None)
    return schema


# ------------------------------------------------------------------ the loaded bundle


def _character_branches(engine, fps_bounds: tuple[float, float]) -> list[dict]:
    """One branch per character: its fps range, its joints (count and names), the bound on
    coordinates. (Any number of frames from 1: a short window is completed, Engine.posted_tail.)"""
    branches = []
    coordinate = {"type": "number", "minimum": -MAX_ABS_POSITION, "maximum": MAX_ABS_POSITION}
    for name, ch in engine.characters.items():
        J = ch.skeleton.n_joints
        joint = {"type": "array", "items": coordinate, "minItems": 3, "maxItems": 3}
        branches.append({"properties": {
            "character": {"const": name},
            "fps": {"minimum": max(0.5 * ch.fps, fps_bounds[0]),
                    "maximum": min(4 * ch.fps, fps_bounds[1])},
            "joints": {"anyOf": [{"type": "null"}, {"const": list(ch.skeleton.names)}]},
            "positions": {"type": "array", "minItems": 1, "maxItems": MAX_FRAMES,
                          "items": {"type": "array", "minItems": J, "maxItems": J,
                                    "items": joint}},
        }})
    return branches


def _start_branches(loaded) -> list[dict]:
    """One branch per database: its name, and `start` naming one of its clips (by index or
    by name) with a frame inside that clip."""
    branches = []
    for name, db in loaded.engine.databases.items():
        first = loaded.clip_ids[name]  # a name stands for its first clip of that name
        clips = []
        for i, clip in enumerate(db.clips):
            ids = [i] + ([clip.name] if first.get(clip.name) == i else [])
            clips.append({"properties": {"clip": {"enum": ids},
                                         "frame": {"minimum": 0, "exclusiveMaximum": clip.frames}}})
        branches.append({"properties": {"database": {"const": name},
                                        "start": {"anyOf": [{"type": "null"}, *clips]}}})
    return branches


def _tag_list(names) -> dict:
    """`tags` / `exclude_tags` naming only these tags (none: an empty list)."""
    if not names:
        return {"type": "array", "maxItems": 0}
    return {"type": "array", "items": {"enum": sorted(names)}}


def _tag_branches(loaded) -> list[dict]:
    """Per database, the tags a request may name: its own alone; any database's tag with
    `databases` (the answer may come from any searched database)."""
    tags = {name: db.index.database.controls.tag_names for name, db in loaded.engine.databases.items()}
    every = sorted({t for names in tags.values() for t in names})
    branches = []
    for name, own in tags.items():
        alone = {"properties": {"database": {"const": name}, "tags": _tag_list(own),
                                "exclude_tags": _tag_list(own),
                                "databases": {"type": "array", "maxItems": 0}}}
        several = {"properties": {"database": {"const": name}, "tags": _tag_list(every),
                                  "exclude_tags": _tag_list(every),
                                  "databases": {"type": "array", "minItems": 1}}}
        branches += [alone, several]
    return branches


def _several_databases(unbounded_pose: bool) -> dict:
    """`databases` never with a session (a session streams in one database); with the
    paper's unbounded pose term not with a start or a continuation either (unbounded_pose:
    a start pose cannot be weighed against another database's)."""
    with_ = ["session", "start", "continuation"] if unbounded_pose else ["session"]
    return {"not": {"anyOf": [{"required": ["databases", name], "properties": {
        "databases": {"minItems": 1}, name: {"not": {"type": "null"}}}} for name in with_]}}


def _one_stream_source() -> dict:
    """At most one of continuation, start and session."""
    pairs = [("continuation", "start"), ("continuation", "session"), ("start", "session")]
    return {"not": {"anyOf": [{"required": list(p), "properties": {
        p[0]: {"not": {"type": "null"}}, p[1]: {"not": {"type": "null"}}}} for p in pairs]}}


def declare_bundle(base: dict, loaded, max_k: int) -> dict:
    """A copy of `base` (declare_errors'd) stating what `loaded` accepts."""
    schema = copy.deepcopy(base)
    components = schema["components"]["schemas"]
    engine = loaded.engine
    characters, databases = list(engine.characters), list(engine.databases)
    for model in ("MatchRequest", "EmbedRequest", "SessionRequest"):
        props = components.get(model, {}).get("properties", {})
        if "character" in props:
            props["character"] = {**props["character"], "enum": characters}
        if "database" in props:
            props["database"] = {**props["database"], "enum": databases}
    fps = (0.0, 1000.0)  # MatchOptions / EmbedRequest: gt=0, le=1000 (0.5 f_c is above 0)
    if "MatchRequest" in components:
        match = components["MatchRequest"]
        match["properties"]["k"] = {**match["properties"]["k"], "maximum": max_k}
        props = match["properties"]
        props["databases"] = {**props["databases"], "items": {"enum": databases}}
        match["allOf"] = [{"anyOf": _character_branches(engine, fps)},
                          {"anyOf": _start_branches(loaded)}, {"anyOf": _tag_branches(loaded)},
                          _one_stream_source(),
                          _several_databases(engine.match_config.max_pose_cost is None)]
    if "EmbedRequest" in components:
        components["EmbedRequest"]["allOf"] = [{"anyOf": _character_branches(engine, fps)}]
    return schema
