#!/usr/bin/env bash
# The first command of the README: install (into ./.venv unless a virtual environment is
# active), generate synthetic biped and quadruped clips, train and publish a bundle, and
# serve it on 127.0.0.1:8000. Extra arguments go to `phasematch demo` (see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${VIRTUAL_ENV:-}" ]; then
  [ -d .venv ] || python3 -m venv .venv
  # shellcheck disable=SC1091
  . .venv/bin/activate
fi
scripts/install.sh build,dev --editable
exec phasematch demo "$@"
