"""`Annotated` dependency aliases: handlers stay short, tests can override them."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from phasematch.server.errors import ApiError
from phasematch.server.settings import Settings
from phasematch.server.state import Loaded, ServerState


def get_state(request: Request) -> ServerState:
    return request.app.state.server


def get_loaded(request: Request) -> Loaded:
    loaded = request.app.state.server.current
    if loaded is None:
        raise ApiError(503, "not_ready", "no bundle is loaded")
    return loaded


def get_settings(request: Request) -> Settings:
    return request.app.state.server.settings


StateDep = Annotated[ServerState, Depends(get_state)]
LoadedDep = Annotated[Loaded, Depends(get_loaded)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
