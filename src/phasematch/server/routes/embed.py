"""POST /v1/embed: a window -> phase, frequency, code, amplitude, manifold point."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from phasematch.server import service
from phasematch.server.deps import StateDep
from phasematch.server.routes.match import as_positions
from phasematch.server.schemas import EmbedPublic, EmbedRequest

router = APIRouter(prefix="/embed", tags=["embed"])


@router.post("", response_model=EmbedPublic,
             responses={413: {"description": "body larger than the limit"},
                        422: {"description": "invalid request"}},
             summary="Embed the latest window of a character on the phase manifold")
async def post_embed(body: EmbedRequest, state: StateDep) -> JSONResponse:
    return JSONResponse(service.embed(state, body.character, as_positions(body.positions),
                                      body.fps, body.joints))
