"""Docker HEALTHCHECK: exit 0 when GET /healthz answers 200 (stdlib only, no curl needed)."""

import os
import sys
import urllib.request

port = os.environ.get("PHASEMATCH_PORT", "8000")
try:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=3) as response:
        sys.exit(0 if response.status == 200 else 1)
except OSError:
    sys.exit(1)
