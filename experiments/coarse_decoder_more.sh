#!/usr/bin/env bash
# An experiment of session 14 (docs/experiments.md): the phase-10 coarse models continued in the
# decoder stage (a new run from their weights, the phase-10 pool settings and head-motion input).
#   usage: experiments/coarse_decoder_more.sh GROOM STEPS LR [OUT_DIR]     e.g. straight 4000 3e-4
# Then: .venv/bin/python experiments/coarse_heldout.py --data runs/stage1_cpu/data_straight \
#         runs/stage1_p10/straight_coarse.pt OUT_DIR/straight_coarse.pt
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
g=$1; steps=$2; lr=$3; D=${4:-runs/s14/cmore}; P10=${P10:-runs/stage1_p10}
mkdir -p "$D"
if [ "$g" = ponytail ]; then data=(--data runs/stage1_pony/data_ponytail --extra-data runs/stage1_pony/data_ponytail_more)
else data=(--data runs/stage1_cpu/data_straight); fi
OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train coarse --out "$D/${g}_coarse.pt" --init-from "$P10/${g}_coarse.pt" \
  "${data[@]}" --feature-pool 2000 --frames 64 --points 8192 --steps "$steps" --lr "$lr" --lr-final-ratio 0.1 --lr-decay-start 0 \
  --preset cpu --seed 0 --threads 1 --quiet --json "$D/${g}_coarse.json" --motion-history 16
