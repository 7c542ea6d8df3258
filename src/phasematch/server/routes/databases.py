"""GET /v1/databases: the characters and target databases of the bundle being served;
GET /v1/databases/{database}/clips and .../clips/{clip}/motion: what a client needs to play
the target without holding the bundle (skeleton, clip table, global joint positions)."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
import orjson
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response

from phasematch import wire
from phasematch.motion import Motion
from phasematch.server.deps import LoadedDep
from phasematch.server.errors import ApiError
from phasematch.server.schemas import (
    CharacterPublic,
    ClipPublic,
    ClipsPublic,
    DatabasePublic,
    DatabasesPublic,
    MotionPublic,
    SkeletonInfoPublic,
    SkeletonPublic,
)
from phasematch.server.state import Loaded

router = APIRouter(prefix="/databases", tags=["databases"])

NOT_FOUND = {404: {"description": "unknown database or clip (`unknown_database`, `unknown_clip`)"}}
Name = Annotated[str, Path(min_length=1, max_length=256)]


@router.get("", response_model=DatabasesPublic, summary="List characters and databases")
def get_databases(loaded: LoadedDep) -> DatabasesPublic:
    e = loaded.engine
    return DatabasesPublic(
        characters={n: CharacterPublic(fps=c.fps, window=c.window, joints=list(c.skeleton.names))
                    for n, c in e.characters.items()},
        databases={n: DatabasePublic(clips=len(d.clips), frames=int(sum(c.frames for c in d.clips)),
                                     fps=d.fps, clip_names=[c.name for c in d.clips],
                                     tags=list(d.index.database.controls.tag_names))
                   for n, d in e.databases.items()},
        format=str(e.manifest.get("format")), bundle=e.version,
        phasematch_version=e.manifest.get("versions", {}).get("phasematch"))


def _database(loaded: Loaded, name: str):
    db = loaded.engine.databases.get(name)
    if db is None:
        raise ApiError(404, "unknown_database", f"unknown database {name!r}; known: "
                       f"{', '.join(loaded.engine.databases)}")
    return db


def _clip_index(loaded: Loaded, database: str, clip: str) -> int:
    """A clip's name, or else its index in the clip table."""
    db = _database(loaded, database)
    found = loaded.clip_ids[database].get(clip)
    if found is None and clip.isdigit() and int(clip) < len(db.clips):
        found = int(clip)
    if found is None:
        raise ApiError(404, "unknown_clip", f"no clip {clip!r} in database {database!r} (give a "
                       f"name from GET /v1/databases/{database}/clips or an index 0 to "
                       f"{len(db.clips) - 1})")
    return found


@router.get("/{database}/clips", response_model=ClipsPublic, responses=NOT_FOUND,
            summary="The clips of a database, with its skeleton")
def get_clips(database: Name, loaded: LoadedDep) -> ClipsPublic:
    db = _database(loaded, database)
    ch = loaded.engine.characters[database]  # a database is named after its character
    sk, info = ch.skeleton.to_dict(), ch.info
    return ClipsPublic(
        database=database, fps=db.fps, frames=int(sum(c.frames for c in db.clips)),
        skeleton=SkeletonPublic(**sk),
        skeleton_info=SkeletonInfoPublic(root=info.root, pairs=[list(p) for p in info.pairs],
                                         feet=list(info.feet), up_axis=info.up_axis),
        clips=[ClipPublic(index=i, name=c.name, frames=c.frames, fps=c.fps, mirrored=c.mirrored,
                          labels=c.labels) for i, c in enumerate(db.clips)],
        bundle=loaded.version)


MOTION_RESPONSES = {
    200: {"content": {wire.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"},
                                        "description": "the binary motion answer (PMM1, see "
                                        "docs/api.md)"}},
          "description": "the clip's motion: JSON (`MotionPublic`) or binary"},
    **NOT_FOUND}


@router.get("/{database}/clips/{clip}/motion", response_model=MotionPublic,
            responses=MOTION_RESPONSES, summary="A clip's global joint positions (JSON or binary)")
def get_motion(database: Name, clip: Name, loaded: LoadedDep, request: Request,
               fmt: Annotated[Literal["json", "binary"] | None, Query(
                   alias="format", description="json or binary; default: binary when the Accept header names "
                               "application/octet-stream, else JSON")] = None,
               local: Annotated[bool, Query(description="also the local rotations and "
                                            "translations (to write BVH)")] = False) -> Response:
    """`clip` is a clip name, or its index in the clip table. Positions come from the
    bundle's local rotations and translations by forward kinematics; phase, frequency and
    amplitude are the database's embedding of each frame."""
    index = _clip_index(loaded, database, clip)
    db = loaded.engine.databases[database]
    c, start = db.clips[index], int(db.clip_starts[index])
    rows = slice(start, start + c.frames)
    skeleton = loaded.engine.characters[database].skeleton
    rotations = np.asarray(db.rotations[rows], dtype=np.float64)
    translations = np.asarray(db.translations[rows], dtype=np.float64)
    arrays = {"positions": Motion(skeleton, c.fps, rotations, translations).global_positions(),
              "phase": db.embedding["phase"][rows], "frequency": db.embedding["frequency"][rows],
              "amplitude": db.embedding["amplitude"][rows]}
    if local:
        arrays |= {"rotations": rotations, "translations": translations}
    header = {"database": database, "clip": c.name, "clip_index": index, "frames": c.frames,
              "fps": c.fps, "joints": list(skeleton.names),
              "parents": [int(p) for p in skeleton.parents], "bundle": loaded.version}
    if fmt is None:
        fmt = "binary" if wire.MEDIA_TYPE in request.headers.get("accept", "") else "json"
    if fmt == "binary":
        return Response(wire.encode_motion(header, arrays), media_type=wire.MEDIA_TYPE)
    body = header | {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()}
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY),
                    media_type="application/json")
