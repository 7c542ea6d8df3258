"""GET /v1/databases: the characters and target databases of the bundle being served."""

from __future__ import annotations

from fastapi import APIRouter

from phasematch.server.deps import LoadedDep
from phasematch.server.schemas import CharacterPublic, DatabasePublic, DatabasesPublic

router = APIRouter(prefix="/databases", tags=["databases"])


@router.get("", response_model=DatabasesPublic, summary="List characters and databases")
def get_databases(loaded: LoadedDep) -> DatabasesPublic:
    e = loaded.engine
    return DatabasesPublic(
        characters={n: CharacterPublic(fps=c.fps, window=c.window, joints=list(c.skeleton.names))
                    for n, c in e.characters.items()},
        databases={n: DatabasePublic(clips=len(d.clips), frames=int(sum(c.frames for c in d.clips)),
                                     fps=d.fps, clip_names=[c.name for c in d.clips])
                   for n, d in e.databases.items()},
        format=str(e.manifest.get("format")), bundle=e.version,
        phasematch_version=e.manifest.get("versions", {}).get("phasematch"))
