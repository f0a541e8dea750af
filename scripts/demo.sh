#!/usr/bin/env bash
# The main job: set-up (idempotent), then the end-to-end demo. Extra arguments go to `dgh demo`;
# paths in them (and the default demo_out/) are relative to the folder you run this from.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
bash "$REPO/scripts/setup.sh"
exec "$REPO/.venv/bin/dgh" demo "$@"
