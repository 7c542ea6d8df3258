"""One pydantic-settings `Settings`: command-line flags, then `PHASEMATCH_*` env vars.

    PHASEMATCH_BUNDLE          bundle directory to serve (required)
    PHASEMATCH_HOST / _PORT / _WORKERS
    PHASEMATCH_THREADS         onnxruntime intra-op and faiss threads per worker (default 1)
    PHASEMATCH_SECRET          HMAC key of the continuation tokens. Unset: a random key per
                               process, so a token only works on the process that issued it;
                               several workers or replicas need one shared secret (`phasematch
                               serve --workers N` generates one and hands it to its workers).
    PHASEMATCH_TOKEN_TTL_S     lifetime of a continuation token (default 60 s)
    PHASEMATCH_SESSION_TTL_S   idle lifetime of a server-side session (default 300 s)
    PHASEMATCH_MAX_SESSIONS    sessions open at once per worker (default 10000)
    PHASEMATCH_ADMIN_TOKEN     bearer token of POST /v1/admin/reload (unset: reload disabled)
    PHASEMATCH_MAX_BODY_BYTES  request body limit (default 1 MiB)
    PHASEMATCH_ENVIRONMENT     "production" (default) or "development" (allows short secrets)
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIN_SECRET_CHARS = 16


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PHASEMATCH_", extra="ignore")

    bundle: Path | None = None
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    workers: int = Field(1, ge=1, le=64)
    threads: int = Field(1, ge=1, le=64)
    secret: SecretStr | None = None
    token_ttl_s: float = Field(60.0, gt=0)
    session_ttl_s: float = Field(300.0, gt=0)
    max_sessions: int = Field(10_000, ge=1, le=10_000_000)
    admin_token: SecretStr | None = None
    max_body_bytes: int = Field(1 << 20, ge=1024)
    max_k: int = Field(10, ge=1, le=100)
    environment: Literal["development", "production"] = "production"
    log_level: str = "info"

    @model_validator(mode="after")
    def _refuse_weak_secrets(self) -> Settings:
        if self.environment == "development":
            return self
        for name in ("secret", "admin_token"):
            value = getattr(self, name)
            if value is not None and len(value.get_secret_value()) < MIN_SECRET_CHARS:
                raise ValueError(f"PHASEMATCH_{name.upper()} must have at least {MIN_SECRET_CHARS} "
                                 "characters outside development")
        return self
