"""Liveness, readiness and metrics (outside /v1: infrastructure, not API)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from phasematch.server.deps import StateDep
from phasematch.server.state import self_test

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is alive")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="A bundle is loaded and answers a self-test query",
            responses={503: {"description": "not ready"}})
async def readyz(state: StateDep) -> JSONResponse:
    loaded = state.current
    if loaded is None:
        return JSONResponse({"error": "not_ready", "detail": "no bundle is loaded"}, status_code=503)
    problem = self_test(loaded)
    if problem:
        return JSONResponse({"error": "not_ready", "detail": problem}, status_code=503)
    return JSONResponse({"status": "ready", "bundle": loaded.version})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(state: StateDep) -> Response:
    return Response(state.metrics.render(), media_type=state.metrics.content_type)
