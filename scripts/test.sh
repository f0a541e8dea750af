#!/usr/bin/env bash
# The test command: set-up (idempotent), then the whole suite, slow end-to-end tests included.
# Extra arguments go to pytest, e.g. scripts/test.sh -m "not slow" -x
# Test paths given relative to the folder you run this from are made absolute before pytest runs in the
# repository (its configuration and the tests' own paths are the repository's).
set -euo pipefail
args=()
for a in "$@"; do
  if [ "${a#-}" = "$a" ] && [ "${a#/}" = "$a" ] && [ -e "${a%%::*}" ]; then a="$PWD/$a"; fi
  args+=("$a")
done
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q ${args[@]+"${args[@]}"}
