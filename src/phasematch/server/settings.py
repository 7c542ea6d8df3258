"""One pydantic-settings `Settings`: `phasematch serve` flags, then `PHASEMATCH_<FIELD>`
environment variables, then the defaults.

Each field carries its own description (``Settings.model_fields[name].description``);
docs/configuration.md is the table for operators, and tests/test_docs.py checks that it
names every field's variable.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIN_SECRET_CHARS = 16


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PHASEMATCH_", extra="ignore")

    bundle: Path | None = Field(None, description="bundle directory to serve (required)")
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535, description="port to bind")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes")
    threads: int = Field(1, ge=1, le=64, description="onnxruntime intra-op, faiss and BLAS "
                         "threads per worker")
    secret: SecretStr | None = Field(None, description="HMAC key of the continuation tokens; "
                                     "unset: a random key per process (serve --workers N "
                                     "makes one for its workers); replicas need one value")
    token_ttl_s: float = Field(60.0, gt=0, description="lifetime of a continuation token, s")
    session_ttl_s: float = Field(300.0, gt=0, description="idle lifetime of a server-side "
                                 "session, s")
    max_sessions: int = Field(10_000, ge=1, le=10_000_000, description="server-side sessions "
                              "open at once per worker; beyond: 429")
    admin_token: SecretStr | None = Field(None, description="bearer token of POST "
                                          "/v1/admin/reload; unset: that route answers 404")
    max_body_bytes: int = Field(1 << 20, ge=1024, description="request body limit in bytes; "
                                "larger bodies get 413")
    max_k: int = Field(10, ge=1, le=100, description="largest k (ranked results) a match "
                       "request may ask for")
    environment: Literal["development", "production"] = Field(
        "production", description="outside development, secret and admin_token need at least "
        f"{MIN_SECRET_CHARS} characters")
    log_level: str = Field("info", description="uvicorn log level")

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
