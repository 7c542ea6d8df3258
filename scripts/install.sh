#!/usr/bin/env bash
# Install phasematch with the given extras (e.g. "server" or "build,dev").
# Used by .ci/run, scripts/demo.sh and every RUN step of the Dockerfile.
#   scripts/install.sh EXTRAS [--editable]
set -euo pipefail
extras=${1:?usage: scripts/install.sh EXTRAS [--editable]}
root=$(cd "$(dirname "$0")/.." && pwd)
if [ "${2:-}" = "--editable" ]; then
  target=(-e "$root[$extras]")
else
  target=("$root[$extras]")
fi
python3 -m pip install --quiet --disable-pip-version-check --no-cache-dir "${target[@]}"
