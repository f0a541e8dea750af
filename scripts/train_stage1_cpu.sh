#!/usr/bin/env bash
# Trains the shipped Stage I checkpoints (cpu preset) on the toy avatar for two grooms, the
# ablation models, and writes the evaluation (results/deformation.{json,md}, results/deformation_flow.png).
#
# What it does, per groom (GROOMS, default: a long straight groom and a ponytail):
#   1. geometry dataset: XPBD simulation of the toy groom on the toy body (cpu preset of
#      dgh_avatar.data.geometry: 2000 strands x 24 vertices, SEQUENCES x FRAMES, 10% held out)
#   2. coarse model (paper losses, lambda_SDF = 0.01) and the no-SDF ablation      (in parallel)
#   3. fine model (anchor = the coarse model) and the no-attention ablation        (in parallel)
#   4. exports the coarse + fine checkpoints without optimiser state to dgh_avatar/checkpoints/
# then evaluates every groom's held-out sequences.
#
# Resumable: rerun the same command after a kill; datasets and trainings continue where they stopped.
# Time on these 2 cores (measured step times, one core per job: coarse ~0.55 s/step, fine ~0.85 s/step):
# per groom ~10 min of simulation, ~70 min of training, ~25 min of evaluation; ~3.5 h for both grooms.
# Quick smoke run of the whole pipeline:  QUICK=1 scripts/train_stage1_cpu.sh
set -euo pipefail
source "$(dirname "$0")/_paths.sh"
caller_paths PY WORK SHIP RESULTS  # the paths you give are relative to your working directory, the defaults to the repository
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
WORK=${WORK:-runs/stage1_cpu}                 # datasets and full (resumable) training checkpoints
SHIP=${SHIP:-dgh_avatar/checkpoints}          # exported checkpoints shipped in the package
RESULTS=${RESULTS:-results}
GROOMS=${GROOMS:-"straight ponytail"}
SEED=${SEED:-0}
EVAL_SEQUENCES=${EVAL_SEQUENCES:-5}         # held-out sequences per groom in the evaluation
EVAL_FRAMES=${EVAL_FRAMES:-}                # first N frames of each (empty: all)
EVAL=${EVAL:-1}                             # 0: train and export only (scripts/ship_stage1.sh evaluates all grooms at once)
if [ "${QUICK:-0}" = 1 ]; then
  SEQUENCES=${SEQUENCES:-6}; FRAMES=${FRAMES:-20}; STRANDS=${STRANDS:-300}
  STEPS_COARSE=${STEPS_COARSE:-20}; STEPS_FINE=${STEPS_FINE:-20}; WORK=${WORK}_quick; SHIP=$WORK/ship; RESULTS=$WORK/results
else
  SEQUENCES=${SEQUENCES:-100}; FRAMES=${FRAMES:-100}; STRANDS=${STRANDS:-2000}
  STEPS_COARSE=${STEPS_COARSE:-3000}; STEPS_FINE=${STEPS_FINE:-3000}
fi
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1   # two jobs side by side, one core each
mkdir -p "$WORK" "$SHIP" "$RESULTS"
train() { "$PY" -m dgh_avatar.cli train "$@" --preset cpu --seed "$SEED" --threads 1 --quiet; }

spec="{\"grooms\": {"
sep=""
for g in $GROOMS; do
  data="$WORK/data_$g"
  # per-groom sequence count: SEQUENCES_<groom> overrides SEQUENCES (e.g. SEQUENCES_ponytail=40)
  seq_var="SEQUENCES_$g"; nseq=${!seq_var:-$SEQUENCES}
  echo "== $g: geometry dataset ($nseq x $FRAMES frames, $STRANDS strands) -> $data"
  # (python -c, not a stdin script: the dataset writer's worker processes are spawned)
  NUMBA_NUM_THREADS=1 "$PY" -c '
import json, sys
from dgh_avatar.data.geometry import preset_config, write_geometry_dataset
out, style, n, frames, strands, seed = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:7])
cfg = preset_config("cpu", style=style, num_sequences=n, frames=frames, num_strands=strands, seed=seed)
print(json.dumps(write_geometry_dataset(out, cfg, workers=2, progress=True), indent=1))
' "$data" "$g" "$nseq" "$FRAMES" "$STRANDS" "$SEED"
  echo "== $g: coarse + coarse without SDF loss"
  train coarse --data "$data" --out "$WORK/${g}_coarse.pt" --steps "$STEPS_COARSE" --json "$WORK/${g}_coarse.json" &
  train coarse --data "$data" --out "$WORK/${g}_coarse_nosdf.pt" --steps "$STEPS_COARSE" --no-sdf --json "$WORK/${g}_coarse_nosdf.json" &
  wait
  echo "== $g: fine + fine without attention"
  train fine --data "$data" --coarse "$WORK/${g}_coarse.pt" --out "$WORK/${g}_fine.pt" --steps "$STEPS_FINE" --json "$WORK/${g}_fine.json" &
  train fine --data "$data" --coarse "$WORK/${g}_coarse.pt" --out "$WORK/${g}_fine_noatt.pt" --steps "$STEPS_FINE" --no-attention --json "$WORK/${g}_fine_noatt.json" &
  wait
  "$PY" - "$WORK" "$SHIP" "$g" <<'PYEOF'
import sys
from dgh_avatar.train.checkpoint import export_for_inference
work, ship, g = sys.argv[1:4]
export_for_inference(f"{work}/{g}_coarse.pt", f"{ship}/stage1_{g}_coarse.pt", keep_canonical=True)
export_for_inference(f"{work}/{g}_fine.pt", f"{ship}/stage1_{g}_fine.pt", keep_canonical=False)
print("exported", g)
PYEOF
  spec="$spec$sep\"$g\": {\"data\": \"$data\", \"split\": \"test\", \"coarse\": \"$WORK/${g}_coarse.pt\", \"fine\": \"$WORK/${g}_fine.pt\", \"coarse_no_sdf\": \"$WORK/${g}_coarse_nosdf.pt\", \"fine_no_attention\": \"$WORK/${g}_fine_noatt.pt\"}"
  sep=", "
done
spec="$spec}}"
echo "$spec" > "$RESULTS/deformation_spec_$(echo $GROOMS | tr ' ' '_').json"
if [ "$EVAL" = 1 ]; then
  echo "== evaluation"
  cp "$RESULTS/deformation_spec_$(echo $GROOMS | tr ' ' '_').json" "$RESULTS/deformation_spec.json"
  OMP_NUM_THREADS=2 NUMBA_NUM_THREADS=2 "$PY" -m dgh_avatar.cli eval deformation --spec "$RESULTS/deformation_spec.json" \
    --max-sequences "$EVAL_SEQUENCES" ${EVAL_FRAMES:+--max-frames "$EVAL_FRAMES"} \
    --out "$RESULTS" --json "$RESULTS/deformation.json" --seed "$SEED" \
    --command-note "scripts/train_stage1_cpu.sh (GROOMS='$GROOMS' SEQUENCES=$SEQUENCES FRAMES=$FRAMES STRANDS=$STRANDS STEPS_COARSE=$STEPS_COARSE STEPS_FINE=$STEPS_FINE SEED=$SEED)"
fi
"$PY" - "$WORK" "$SHIP" "$GROOMS" <<'PYEOF'
import json, sys, time
work, ship, grooms = sys.argv[1], sys.argv[2], sys.argv[3].split()
import os
path = f"{ship}/stage1_record.json"
rec = json.load(open(path)) if os.path.exists(path) else {"made_by": "scripts/train_stage1_cpu.sh", "grooms": {}}
for g in grooms:  # other grooms' entries (earlier invocations) are kept
    rec["grooms"][g] = {k: json.load(open(f"{work}/{g}_{k}.json")) for k in ("coarse", "coarse_nosdf", "fine", "fine_noatt")}
    rec["grooms"][g]["date"] = time.strftime("%Y-%m-%d")
    rec["grooms"][g]["work"] = work
tmp = path + ".tmp"
json.dump(rec, open(tmp, "w"), indent=1, default=str)
os.replace(tmp, path)
print("wrote", f"{ship}/stage1_record.json")
PYEOF
