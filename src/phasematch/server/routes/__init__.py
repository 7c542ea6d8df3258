"""One router per resource, each with its prefix and tags; `api_router` mounts them."""

from __future__ import annotations

from fastapi import APIRouter

from phasematch.server.routes import admin, databases, embed, match, sessions

api_router = APIRouter(prefix="/v1")
for module in (match, embed, sessions, databases, admin):
    api_router.include_router(module.router)
