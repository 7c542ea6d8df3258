"""POST /v1/sessions, DELETE /v1/sessions/{id}: server-side streams (see server/sessions.py)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from phasematch.engine import MatchRequestError
from phasematch.server.deps import LoadedDep, StateDep
from phasematch.server.errors import ApiError
from phasematch.server.schemas import SessionPublic, SessionRequest

router = APIRouter(prefix="/sessions", tags=["sessions"])


@router.post("", response_model=SessionPublic, status_code=201,
             responses={422: {"description": "unknown character or database"},
                        429: {"description": "the session cap is reached"}},
             summary="Open a server-side stream (pass `session` with each match)")
def post_session(body: SessionRequest, state: StateDep, loaded: LoadedDep) -> SessionPublic:
    try:
        loaded.engine.character(body.character)
        loaded.engine.database(body.database)
    except MatchRequestError as exc:
        raise ApiError(422, exc.code, exc.detail) from None
    s = state.sessions.create(body.character, body.database, loaded.version)
    return SessionPublic(session=s.id, character=s.character, database=s.database,
                         ttl_s=state.sessions.ttl_s)


@router.delete("/{session_id}", status_code=204, responses={404: {"description": "no such session"}},
               summary="Close a server-side stream")
def delete_session(session_id: str, state: StateDep) -> Response:
    if not state.sessions.close(session_id):
        raise ApiError(404, "unknown_session", "no such session on this server")
    return Response(status_code=204)
