#!/usr/bin/env bash
# Install phasematch with the given extras (e.g. "server" or "build,dev"), every
# dependency at the exact version of requirements/lock.txt (scripts/lock.sh makes it).
# Used by .ci/run, scripts/demo.sh and every RUN step of the Dockerfile; it installs into
# whichever python3 comes first on PATH (activate a virtual environment first).
#   scripts/install.sh EXTRAS [--editable]
set -euo pipefail
extras=${1:?usage: scripts/install.sh EXTRAS [--editable]}
root=$(cd "$(dirname "$0")/.." && pwd)
if [ "${2:-}" = "--editable" ]; then
  target=(-e "$root[$extras]")
else
  target=("$root[$extras]")
fi
python3 -m pip install --quiet --disable-pip-version-check --no-cache-dir \
  --constraint "$root/requirements/lock.txt" "${target[@]}"
