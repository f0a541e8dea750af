#!/usr/bin/env bash
# How the shipped Stage I checkpoints (dgh_avatar/checkpoints/stage1_*) and their evaluation
# (results/deformation.{json,md}, results/deformation_flow.png) were made, on the 2-core CPU machine
# in one working session: a straight groom at the cpu preset's full data size, a ponytail on a
# smaller dataset (1000 strands, 30 sequences x 60 frames) and fewer steps, then both evaluated on
# their held-out sequences (the first EVAL_SEQUENCES, first EVAL_FRAMES frames each).
# Resumable: rerun after a kill. Bigger budgets: raise the STEPS_* / SEQUENCES values below.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EVAL_SEQUENCES=${EVAL_SEQUENCES:-2}
EVAL_FRAMES=${EVAL_FRAMES:-40}
GROOMS=straight WORK=runs/stage1_cpu SEQUENCES=100 FRAMES=100 STRANDS=2000 STEPS_COARSE=1200 STEPS_FINE=800 EVAL=0 \
  bash scripts/train_stage1_cpu.sh
GROOMS=ponytail WORK=runs/stage1_pony SEQUENCES=30 FRAMES=60 STRANDS=1000 STEPS_COARSE=600 STEPS_FINE=400 EVAL=0 \
  bash scripts/train_stage1_cpu.sh
"$PY" - <<'PYEOF'
import json
a = json.load(open("results/deformation_spec_straight.json"))["grooms"]
b = json.load(open("results/deformation_spec_ponytail.json"))["grooms"]
json.dump({"grooms": {**a, **b}}, open("results/deformation_spec.json", "w"), indent=1)
PYEOF
OMP_NUM_THREADS=2 NUMBA_NUM_THREADS=2 "$PY" -m dgh_avatar.train.cli eval deformation --spec results/deformation_spec.json \
  --max-sequences "$EVAL_SEQUENCES" --max-frames "$EVAL_FRAMES" --out results --json results/deformation.json --seed 0 \
  --command-note "scripts/ship_stage1.sh (EVAL_SEQUENCES=$EVAL_SEQUENCES EVAL_FRAMES=$EVAL_FRAMES)"
