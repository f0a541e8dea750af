#!/usr/bin/env bash
# How the shipped Stage I checkpoints (dgh_avatar/checkpoints/stage1_*) and their evaluation
# (results/deformation.{json,md}, results/deformation_flow.png) were made, on the 2-core CPU machine
# over two working sessions:
#   phase 1: a straight groom at the cpu preset's full data size, a ponytail on a smaller dataset
#            (1000 strands, 30 sequences x 60 frames) and fewer steps (scripts/train_stage1_cpu.sh:
#            coarse, coarse without SDF loss, fine and fine without attention, teacher-forced);
#   phase 2: both fine models of each groom (with and without attention, the same recipe) continue
#            their phase-1 runs (copied to runs/stage1_roll) with self-rollout chains
#            (rollout_probability 0.75, chains of up to 40 frames, input noise 3): the phase-1 fine
#            models drifted on their own outputs (exposure bias; see dgh_avatar/train/stage1.py);
# then both grooms are evaluated on their held-out sequences (the first EVAL_SEQUENCES, first
# EVAL_FRAMES frames each). Resumable: rerun after a kill. Bigger budgets: raise the STEPS_* values.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EVAL_SEQUENCES=${EVAL_SEQUENCES:-2}
EVAL_FRAMES=${EVAL_FRAMES:-40}
ROLL=${ROLL:-runs/stage1_roll}
ROLL_STEPS_straight=${ROLL_STEPS_straight:-1100}   # phase 1 ends at 800 fine steps
ROLL_STEPS_ponytail=${ROLL_STEPS_ponytail:-600}    # phase 1 ends at 400
GROOMS=straight WORK=runs/stage1_cpu SEQUENCES=100 FRAMES=100 STRANDS=2000 STEPS_COARSE=1200 STEPS_FINE=800 EVAL=0 \
  bash scripts/train_stage1_cpu.sh
GROOMS=ponytail WORK=runs/stage1_pony SEQUENCES=30 FRAMES=60 STRANDS=1000 STEPS_COARSE=600 STEPS_FINE=400 EVAL=0 \
  bash scripts/train_stage1_cpu.sh

echo "== phase 2: self-rollout fine-tuning -> $ROLL"
mkdir -p "$ROLL"
roll() {  # groom work variant extra-flags...
  local g=$1 work=$2 v=$3; shift 3
  local steps_var="ROLL_STEPS_$g"
  if [ ! -f "$ROLL/${g}_${v}.pt" ]; then  # start from the phase-1 run (its log continues too)
    cp "$work/${g}_${v}.pt" "$ROLL/${g}_${v}.pt"
    cp "$work/${g}_${v}.metrics.jsonl" "$ROLL/${g}_${v}.metrics.jsonl"
  fi
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.train.cli train fine --data "$work/data_$g" --coarse "$work/${g}_coarse.pt" \
    --out "$ROLL/${g}_${v}.pt" --steps "${!steps_var}" --preset cpu --seed 0 --threads 1 --quiet \
    --rollout-probability 0.75 --rollout-length 40 --input-noise 3 --json "$ROLL/${g}_${v}.json" "$@"
}
for g in straight ponytail; do
  work=runs/stage1_cpu; [ "$g" = ponytail ] && work=runs/stage1_pony
  roll "$g" "$work" fine &
  roll "$g" "$work" fine_noatt --no-attention &
  wait
done
"$PY" - "$ROLL" <<'PYEOF'
import json, os, sys, time
from dgh_avatar.train.checkpoint import export_for_inference
roll = sys.argv[1]
path = "dgh_avatar/checkpoints/stage1_record.json"
rec = json.load(open(path))
for g in ("straight", "ponytail"):
    export_for_inference(f"{roll}/{g}_fine.pt", f"dgh_avatar/checkpoints/stage1_{g}_fine.pt", keep_canonical=False)
    for v in ("fine", "fine_noatt"):
        rec["grooms"][g][f"{v}_rollout"] = json.load(open(f"{roll}/{g}_{v}.json"))
    rec["grooms"][g]["phase2"] = {"date": time.strftime("%Y-%m-%d"), "work": roll,
                                  "note": "fine and fine_noatt continue their phase-1 runs with self-rollout chains "
                                          "(scripts/ship_stage1.sh phase 2); the shipped fine model is fine_rollout"}
tmp = path + ".tmp"
json.dump(rec, open(tmp, "w"), indent=1, default=str)
os.replace(tmp, path)
print("exported the phase-2 fine models and updated", path)
spec = {"grooms": {}}
for g, work in (("straight", "runs/stage1_cpu"), ("ponytail", "runs/stage1_pony")):
    spec["grooms"][g] = {"data": f"{work}/data_{g}", "split": "test", "coarse": f"{work}/{g}_coarse.pt",
                         "fine": f"{roll}/{g}_fine.pt", "coarse_no_sdf": f"{work}/{g}_coarse_nosdf.pt",
                         "fine_no_attention": f"{roll}/{g}_fine_noatt.pt"}
json.dump(spec, open("results/deformation_spec.json", "w"), indent=1)
PYEOF
OMP_NUM_THREADS=2 NUMBA_NUM_THREADS=2 "$PY" -m dgh_avatar.train.cli eval deformation --spec results/deformation_spec.json \
  --max-sequences "$EVAL_SEQUENCES" --max-frames "$EVAL_FRAMES" --out results --json results/deformation.json --seed 0 \
  --command-note "scripts/ship_stage1.sh (EVAL_SEQUENCES=$EVAL_SEQUENCES EVAL_FRAMES=$EVAL_FRAMES)"
