"""The app factory: `create_app(settings)`; uvicorn's factory mode calls it with none
(settings from PHASEMATCH_* env vars). The bundle is loaded in the lifespan."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from pathlib import Path

from anyio import to_thread
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from phasematch.server.errors import install_handlers
from phasematch.server.metrics import Metrics
from phasematch.server.middleware import Guard
from phasematch.server.openapi import declare_bundle, declare_errors
from phasematch.server.routes import api_router, health, match
from phasematch.server.schemas import MatchRequest
from phasematch.server.settings import Settings
from phasematch.server.state import ServerState

log = logging.getLogger("phasematch.server")
VIEWER = Path(__file__).parent / "viewer"  # the browser viewer: static ES modules, no build step


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = Metrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        state.start()
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError, AttributeError):
            loop.add_signal_handler(signal.SIGHUP, lambda: loop.create_task(_sighup(state)))
        try:
            yield
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError, AttributeError):
                loop.remove_signal_handler(signal.SIGHUP)
            state.close()

    state = ServerState(settings, metrics)
    # /docs and /redoc with their scripts from the fastapi-offline package: FastAPI's own
    # pages load them from a CDN, and stay blank on a machine without Internet access.
    app = FastAPIOffline(title="phasematch", version="1", lifespan=lifespan,
                         description="Cross-morphology motion matching on a learned phase "
                         "manifold.")
    app.state.server = state
    install_handlers(app)
    app.include_router(api_router)
    app.include_router(health.router)
    app.mount("/viewer", StaticFiles(directory=VIEWER, html=True), name="viewer")
    # POST /v1/match answered ahead of FastAPI's routing (see MatchEndpoint), inside Guard
    app.add_middleware(match.MatchEndpoint, path=api_router.prefix + match.router.prefix)
    app.add_middleware(Guard, metrics=metrics, max_body_bytes=settings.max_body_bytes)
    app.openapi = _openapi_with_match_request(app)
    return app


async def _sighup(state: ServerState) -> None:
    try:
        new, _ = await to_thread.run_sync(state.reload, None)
        log.info("SIGHUP: reloaded bundle %s", new.version)
    except Exception as exc:  # noqa: BLE001 (a signal handler logs every failure, never dies)
        log.error("SIGHUP: reload refused, the old bundle keeps serving: %s", exc)


def _openapi_with_match_request(app: FastAPI):
    """POST /v1/match reads its body itself (JSON or binary): add its JSON schema; every
    error as `{error, detail}`; with a bundle loaded, what it accepts (server.openapi)."""
    original = app.openapi
    live: dict = {}  # bundle hash -> its document (a reload changes characters, clips)

    def openapi():
        if app.openapi_schema is None:
            schema = original()
            defs = MatchRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, sub in defs.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components["MatchRequest"] = defs
            app.openapi_schema = declare_errors(schema)
        state = app.state.server
        loaded = state.current
        if loaded is None:
            return app.openapi_schema
        if loaded.version not in live:
            live.clear()
            live[loaded.version] = declare_bundle(app.openapi_schema, loaded,
                                                  state.settings.max_k)
        return live[loaded.version]

    return openapi
