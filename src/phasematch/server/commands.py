"""`phasematch serve BUNDLE`: the HTTP service under uvicorn."""

from __future__ import annotations

import argparse
import os
import secrets
import sys

from phasematch.errors import positive


def register(sub) -> None:
    p = sub.add_parser(
        "serve", help="serve a bundle over HTTP (match, embed, streaming, databases)",
        description="FastAPI under uvicorn; routes under /v1, OpenAPI at /docs, plus /healthz, "
        "/readyz and /metrics. Every option can also be set with a PHASEMATCH_* environment "
        "variable (PHASEMATCH_SECRET, PHASEMATCH_ADMIN_TOKEN, PHASEMATCH_TOKEN_TTL_S, "
        "PHASEMATCH_MAX_BODY_BYTES, PHASEMATCH_THREADS, ...).")
    p.add_argument("bundle", nargs="?", default=None,
                   help="bundle directory (default: $PHASEMATCH_BUNDLE)")
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--workers", type=positive(int), default=None, help="worker processes (default 1)")
    p.add_argument("--threads", type=positive(int), default=None,
                   help="onnxruntime/faiss threads per worker (default 1)")
    p.add_argument("--log-level", default=None, help="uvicorn log level (default info)")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from phasematch.bundle import BundleError, read_manifest
    from phasematch.server.settings import Settings

    overrides = {k: v for k, v in (("bundle", args.bundle), ("host", args.host),
                                   ("port", args.port), ("workers", args.workers),
                                   ("threads", args.threads), ("log_level", args.log_level))
                 if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or "settings"
        print(f"phasematch serve: error: {field}: {first['msg']}", file=sys.stderr)
        return 2
    if settings.bundle is None:
        print("phasematch serve: error: give BUNDLE or set PHASEMATCH_BUNDLE", file=sys.stderr)
        return 2
    try:
        read_manifest(settings.bundle)  # fail fast and clearly; the app verifies it in full
    except BundleError as exc:
        print(f"phasematch serve: error: {exc}", file=sys.stderr)
        return 2
    common = dict(host=settings.host, port=settings.port, log_level=settings.log_level,
                  access_log=False, lifespan="on")
    if settings.workers == 1:
        from phasematch.server.app import create_app

        uvicorn.run(create_app(settings), **common)
        return 0
    # Several workers: each imports the factory and reads its settings from the environment,
    # so hand them the same values, including one shared token secret.
    env = {"PHASEMATCH_" + k.upper(): str(v) for k, v in overrides.items()}
    env["PHASEMATCH_BUNDLE"] = str(settings.bundle.resolve())
    if settings.secret is None:
        env["PHASEMATCH_SECRET"] = secrets.token_urlsafe(32)
    os.environ.update(env)
    uvicorn.run("phasematch.server.app:create_app", factory=True, workers=settings.workers, **common)
    return 0
