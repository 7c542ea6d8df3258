"""POST /v1/admin/reload: swap in a new bundle while requests keep being answered."""

from __future__ import annotations

import hmac
from typing import Annotated

from anyio import to_thread
from fastapi import APIRouter, Body, Header

from phasematch.bundle import BundleError
from phasematch.server.deps import StateDep
from phasematch.server.errors import ApiError
from phasematch.server.schemas import ReloadPublic, ReloadRequest

router = APIRouter(prefix="/admin", tags=["admin"])


def check_admin(state, authorization: str | None) -> None:
    token = state.settings.admin_token
    if token is None:
        raise ApiError(404, "admin_disabled", "the admin API is disabled (no admin token is set)")
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not given:
        raise ApiError(401, "unauthorized", "send Authorization: Bearer <admin token>",
                       headers={"WWW-Authenticate": "Bearer"})
    if not hmac.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ApiError(403, "forbidden", "the admin token is wrong")


@router.post("/reload", response_model=ReloadPublic,
             responses={401: {"description": "no bearer token"}, 403: {"description": "wrong token"},
                        404: {"description": "admin API disabled"},
                        409: {"description": "the new bundle failed its checks; the old one serves"}},
             summary="Load a bundle (verified) and swap it in atomically")
async def post_reload(state: StateDep,
                      authorization: Annotated[str | None, Header()] = None,
                      body: Annotated[ReloadRequest | None, Body()] = None) -> ReloadPublic:
    check_admin(state, authorization)
    path = body.bundle if body is not None else None
    try:
        new, old = await to_thread.run_sync(state.reload, path)
    except BundleError as exc:
        raise ApiError(409, "bundle_refused", f"the bundle was refused and the old one keeps "
                       f"serving: {exc}") from None
    return ReloadPublic(bundle=new.version, previous=old.version if old else None, path=str(new.path))
