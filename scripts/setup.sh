#!/usr/bin/env bash
# One-time (idempotent) set-up for a fresh machine: system packages, a venv at .venv/, pinned
# pip packages, and dgh-avatar itself in editable mode. Called by scripts/demo.sh and
# scripts/test.sh; safe to run again (it skips what is already done).
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
command -v "$PY" >/dev/null || { echo "setup: $PY not found; install Python >= 3.10 (Debian: apt-get install python3 python3-venv)" >&2; exit 1; }

# System libraries: open3d needs libusb; the viewer tests need a virtual X server and Mesa EGL.
APT_PKGS="libusb-1.0-0 xvfb libegl1 libgl1 libgles2"
missing=""
for p in $APT_PKGS; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages:$missing"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null || true
    apt-get install -y -qq $missing >/dev/null
  else
    echo "setup: warning: missing system packages:$missing (install them as root: apt-get install$missing);" \
         "open3d-based mesh SDFs and the viewer need them" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi

# Reinstall only when the pins change.
stamp=.venv/.dgh-requirements.sha
want=$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing pinned packages (requirements.txt)"
  .venv/bin/pip install -q -r requirements.txt 2>&1 | grep -v "is ignored: it is neither" || true
  .venv/bin/python -c "import torch, numpy, numba, plyfile" || { echo "setup: pip install failed" >&2; exit 1; }
  .venv/bin/pip install -q --no-deps -e . 2>&1 | grep -v "is ignored: it is neither" || true
  .venv/bin/python -c "import dgh_avatar.adapters" || { echo "setup: installing dgh-avatar failed" >&2; exit 1; }
  echo "$want" > "$stamp"
fi
