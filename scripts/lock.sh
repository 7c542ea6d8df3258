#!/usr/bin/env bash
# Regenerate requirements/lock.txt, the exact versions of every extra that
# scripts/install.sh, .ci/run and the Dockerfile install (as pip constraints).
# Run it after changing a dependency in pyproject.toml, then run the tests.
#   pip install pip-tools && scripts/lock.sh [--upgrade]
set -euo pipefail
cd "$(dirname "$0")/.."
# phasematch itself is left out (its build extra names phasematch[server]: the lock would
# pin this folder's path); pip and setuptools as pip-compile leaves them out by default.
CUSTOM_COMPILE_COMMAND=scripts/lock.sh pip-compile --all-extras --strip-extras \
  --no-emit-index-url --no-emit-find-links --quiet \
  --unsafe-package phasematch --unsafe-package pip --unsafe-package setuptools \
  --output-file requirements/lock.txt "$@" pyproject.toml
# A local torch CPU build resolves as 2.13.0+cpu; "==2.13.0" admits it and PyPI's build alike.
sed -i -E 's/^(torch==[0-9.]+)\+cpu$/\1/' requirements/lock.txt
