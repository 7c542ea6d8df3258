#!/usr/bin/env bash
# Build a bundle into OUT: the synthetic demo bundle, or from BVH folders given as
# NAME=DIR arguments (then a full `phasematch build`). Used by the Dockerfile's build stage.
#   scripts/build-bundle.sh OUT [NAME=DIR ...]
set -euo pipefail
out=${1:?usage: scripts/build-bundle.sh OUT [NAME=DIR ...]}
shift
if [ $# -eq 0 ]; then
  work=$(mktemp -d)
  phasematch demo --out "$work" --no-serve --quiet
  rm -rf "$out"
  mv "$work/bundle" "$out"
  rm -rf "$work"
else
  chars=()
  for c in "$@"; do chars+=(--character "$c"); done
  phasematch build "${chars[@]}" --out "$out" --quiet
fi
