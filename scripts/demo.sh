#!/usr/bin/env bash
# The main job: set-up (idempotent), then the end-to-end demo. Extra arguments go to `dgh demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/dgh demo "$@"
