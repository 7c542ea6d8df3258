"""Liveness, readiness and metrics (outside /v1: infrastructure, not API)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from phasematch.server.deps import StateDep
from phasematch.server.state import disk_state, self_test

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is alive")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="A bundle is loaded and answers a self-test query",
            description="200 `{status: ready, bundle, disk}` where `disk` is `as loaded`, "
            "`replaced` (the served path now holds another bundle: reload to switch) or "
            "`removed` (the directory is gone; the server answers from memory), with a "
            "`detail` sentence unless `as loaded`.",
            responses={503: {"description": "not ready"}})
async def readyz(state: StateDep) -> JSONResponse:
    loaded = state.current
    if loaded is None:
        return JSONResponse({"error": "not_ready", "detail": "no bundle is loaded"}, status_code=503)
    problem = self_test(loaded)
    if problem:
        return JSONResponse({"error": "not_ready", "detail": problem}, status_code=503)
    disk, detail = disk_state(loaded)
    body = {"status": "ready", "bundle": loaded.version, "disk": disk}
    if detail:
        body["detail"] = detail
    return JSONResponse(body)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(state: StateDep) -> Response:
    return Response(state.metrics.render(), media_type=state.metrics.content_type)
