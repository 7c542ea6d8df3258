"""`phasematch serve BUNDLE`: the HTTP service under uvicorn; `phasematch view BUNDLE`: the
same server, with the URL of its browser viewer printed (and opened) once it is ready."""

from __future__ import annotations

import argparse
import os
import secrets
import sys
import threading
from urllib.parse import urlencode

from phasematch.errors import positive


def _options(p) -> None:
    p.add_argument("bundle", nargs="?", default=None,
                   help="bundle directory (default: $PHASEMATCH_BUNDLE)")
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")


def register(sub) -> None:
    v = sub.add_parser(
        "view", help="serve a bundle and open its browser viewer",
        description="`phasematch serve BUNDLE` with one worker, printing the viewer's URL "
        "(/viewer/) once the bundle is loaded and opening it in the default browser. "
        "The page streams a source clip to POST /v1/match and plays the target beside it.")
    _options(v)
    v.add_argument("--no-browser", action="store_true", help="print the URL only")
    v.add_argument("--source", help="the source character the page starts with")
    v.add_argument("--target", help="the target database the page starts with")
    v.set_defaults(func=_view, workers=1, threads=None, log_level="warning")
    p = sub.add_parser(
        "serve", help="serve a bundle over HTTP (match, embed, streaming, databases)",
        description="FastAPI under uvicorn; routes under /v1, OpenAPI at /docs, plus /healthz, "
        "/readyz and /metrics. Every option can also be set with a PHASEMATCH_* environment "
        "variable (PHASEMATCH_SECRET, PHASEMATCH_ADMIN_TOKEN, PHASEMATCH_TOKEN_TTL_S, "
        "PHASEMATCH_MAX_BODY_BYTES, PHASEMATCH_THREADS, ...).")
    _options(p)
    p.add_argument("--workers", type=positive(int), default=None, help="worker processes (default 1)")
    p.add_argument("--threads", type=positive(int), default=None,
                   help="onnxruntime/faiss threads per worker (default 1)")
    p.add_argument("--log-level", default=None, help="uvicorn log level (default info)")
    p.set_defaults(func=_serve)


def viewer_url(host: str, port: int, source: str | None = None, target: str | None = None) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host  # a bind-all address
    shown = f"[{shown}]" if ":" in shown else shown
    query = urlencode([(k, v) for k, v in (("source", source), ("target", target)) if v])
    return f"http://{shown}:{port}/viewer/" + (f"?{query}" if query else "")


def _view(args: argparse.Namespace) -> int:
    # lazy, as every import in this module's functions: `phasematch --help` stays fast, and
    # runs without the server extra
    import time
    import urllib.request
    import webbrowser

    def announce(settings) -> None:
        # Once /readyz answers (the bundle is loaded and self-tested), or never.
        url = viewer_url(settings.host, settings.port, args.source, args.target)
        ready = url.split("/viewer/")[0] + "/readyz"
        for _ in range(1200):
            try:
                with urllib.request.urlopen(ready, timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.25)
        else:
            return
        print(f"viewer: {url}", flush=True)
        if not args.no_browser:
            webbrowser.open(url)

    return _serve(args, on_start=announce)


def _serve(args: argparse.Namespace, on_start=None) -> int:
    import uvicorn  # lazy: see _view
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
    if on_start is not None:
        threading.Thread(target=on_start, args=(settings,), daemon=True).start()
    else:
        print(f"viewer: {viewer_url(settings.host, settings.port)}", file=sys.stderr, flush=True)
    common = dict(host=settings.host, port=settings.port, log_level=settings.log_level,
                  access_log=False, lifespan="on")
    if settings.workers == 1:
        from phasematch.server.app import create_app  # lazy: see _view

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
