"""The HTTP service: FastAPI under uvicorn, numpy + onnxruntime + faiss only (never torch).

    phasematch serve BUNDLE --port 8000          # or: uvicorn --factory phasematch.server.app:create_app

The app is built by `phasematch.server.app.create_app(settings)`; the bundle is loaded
in the lifespan, never at import. Routes live in `phasematch.server.routes`, one module
per resource under the `/v1` prefix.
"""

from __future__ import annotations

__all__ = ["Settings", "create_app"]


def __getattr__(name: str):  # lazy: `import phasematch.server` stays cheap
    if name == "create_app":
        from phasematch.server.app import create_app

        return create_app
    if name == "Settings":
        from phasematch.server.settings import Settings

        return Settings
    raise AttributeError(name)
