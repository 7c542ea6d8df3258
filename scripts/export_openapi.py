"""Write the server's OpenAPI document to docs/openapi.json (or the path given).

    python scripts/export_openapi.py [OUT.json]

The app is built with `create_app` and never started, so no bundle is loaded (the
bundle is read in the lifespan only) and nothing listens on a port. The settings
are the defaults, built without reading PHASEMATCH_* variables, so the environment
does not change (or break) the result.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "openapi.json"


def openapi_schema() -> dict:
    from pydantic import SecretStr

    from phasematch.server.app import create_app
    from phasematch.server.settings import Settings

    # model_construct: defaults only, no env vars; a fixed secret avoids the warning
    # about a per-process key (no token is ever signed here).
    settings = Settings.model_construct(secret=SecretStr("openapi-export-not-a-secret"))
    return create_app(settings).openapi()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else DEFAULT_OUT
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(openapi_schema(), indent=2, sort_keys=True) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
