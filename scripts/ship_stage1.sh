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
#   phase 3: the coarse models were still improving when phase 1 stopped (held-out L2 of the straight
#            coarse model: 0.0317 at 1200 steps, 0.0281 at 1800; its noisy training loss hid it), so both coarse models of
#            each groom (with and without SDF loss) continue their runs (copied to runs/stage1_p3) to
#            1.5x their steps, and both fine models continue their phase-2 runs on the new coarse
#            model's anchors (same chain recipe) for P3_FINE_STEPS_<groom> steps in all. The straight
#            coarse models go 1200 -> 1800 steps (session 4); the ponytail's, stopped at 600 while their
#            training loss was still falling steeply, go 600 -> 1500 (session 5; P3_GROOMS=ponytail ran
#            only that groom's phase 3, the straight one being done);
# then both grooms are evaluated on their held-out sequences (the first EVAL_SEQUENCES, first
# EVAL_FRAMES frames each). Resumable: rerun after a kill (FROM_PHASE=3 skips phases 1 and 2 once they
# are done). Bigger budgets: raise the STEPS_* values.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
EVAL_SEQUENCES=${EVAL_SEQUENCES:-2}
EVAL_FRAMES=${EVAL_FRAMES:-40}
ROLL=${ROLL:-runs/stage1_roll}
ROLL_STEPS_straight=${ROLL_STEPS_straight:-1100}   # phase 1 ends at 800 fine steps
ROLL_STEPS_ponytail=${ROLL_STEPS_ponytail:-600}    # phase 1 ends at 400
P3=${P3:-runs/stage1_p3}
P3_COARSE_STEPS_straight=${P3_COARSE_STEPS_straight:-1800}  # phase 1 ends at 1200
P3_COARSE_STEPS_ponytail=${P3_COARSE_STEPS_ponytail:-1500}  # phase 1 ends at 600
P3_FINE_STEPS_straight=${P3_FINE_STEPS_straight:-1200}      # phase 2 ends at 1100
P3_FINE_STEPS_ponytail=${P3_FINE_STEPS_ponytail:-700}       # phase 2 ends at 600
P3_GROOMS=${P3_GROOMS:-straight ponytail}  # whose phase-3 trainings to run (both are exported and evaluated)
CHAINS=(--rollout-probability 0.75 --rollout-length 40 --input-noise 3)  # the self-rollout recipe of phases 2 and 3
cont() {  # from-folder to-folder groom variant kind steps flags...: copy a run once (its log continues too), then continue it
  local src=$1 dst=$2 g=$3 v=$4 kind=$5 steps=$6; shift 6
  if [ ! -f "$dst/${g}_${v}.pt" ]; then
    cp "$src/${g}_${v}.pt" "$dst/${g}_${v}.pt"
    cp "$src/${g}_${v}.metrics.jsonl" "$dst/${g}_${v}.metrics.jsonl"
  fi
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.train.cli train "$kind" --out "$dst/${g}_${v}.pt" --steps "$steps" --preset cpu \
    --seed 0 --threads 1 --quiet --json "$dst/${g}_${v}.json" "$@"
}
if [ "${FROM_PHASE:-1}" -le 2 ]; then  # FROM_PHASE=3 skips the finished phases (their reruns are slow no-ops)
GROOMS=straight WORK=runs/stage1_cpu SEQUENCES=100 FRAMES=100 STRANDS=2000 STEPS_COARSE=1200 STEPS_FINE=800 EVAL=0 \
  bash scripts/train_stage1_cpu.sh
GROOMS=ponytail WORK=runs/stage1_pony SEQUENCES=30 FRAMES=60 STRANDS=1000 STEPS_COARSE=600 STEPS_FINE=400 EVAL=0 \
  bash scripts/train_stage1_cpu.sh

echo "== phase 2: self-rollout fine-tuning -> $ROLL"
mkdir -p "$ROLL"
for g in straight ponytail; do
  work=runs/stage1_cpu; [ "$g" = ponytail ] && work=runs/stage1_pony
  rs="ROLL_STEPS_$g"
  p2=(--data "$work/data_$g" --coarse "$work/${g}_coarse.pt" "${CHAINS[@]}")
  cont "$work" "$ROLL" "$g" fine fine "${!rs}" "${p2[@]}" &
  cont "$work" "$ROLL" "$g" fine_noatt fine "${!rs}" "${p2[@]}" --no-attention &
  wait
done
"$PY" - "$ROLL" <<'PYEOF'
import json, sys, time
from dgh_avatar.io_utils import write_json
roll = sys.argv[1]
path = "dgh_avatar/checkpoints/stage1_record.json"
rec = json.load(open(path))
for g in ("straight", "ponytail"):  # recorded only: phase 3 continues these runs and exports the result
    for v in ("fine", "fine_noatt"):
        rec["grooms"][g][f"{v}_rollout"] = json.load(open(f"{roll}/{g}_{v}.json"))
    rec["grooms"][g]["phase2"] = {"date": time.strftime("%Y-%m-%d"), "work": roll,
                                  "note": "fine and fine_noatt continue their phase-1 runs with self-rollout chains "
                                          "(scripts/ship_stage1.sh phase 2); phase 3 continues them"}
write_json(path, rec, indent=1)
print("recorded the phase-2 runs in", path)
PYEOF
fi  # FROM_PHASE

echo "== phase 3: longer coarse training, fine models continued on its anchors -> $P3"
mkdir -p "$P3"
for g in $P3_GROOMS; do
  work=runs/stage1_cpu; [ "$g" = ponytail ] && work=runs/stage1_pony
  cs="P3_COARSE_STEPS_$g"; fs="P3_FINE_STEPS_$g"
  cont "$work" "$P3" "$g" coarse coarse "${!cs}" --data "$work/data_$g" &
  cont "$work" "$P3" "$g" coarse_nosdf coarse "${!cs}" --data "$work/data_$g" --no-sdf &
  wait
  p3=(--data "$work/data_$g" --coarse "$P3/${g}_coarse.pt" "${CHAINS[@]}")
  cont "$ROLL" "$P3" "$g" fine fine "${!fs}" "${p3[@]}" &
  cont "$ROLL" "$P3" "$g" fine_noatt fine "${!fs}" "${p3[@]}" --no-attention &
  wait
done
"$PY" - "$P3" <<'PYEOF'
import json, sys, time
from dgh_avatar.io_utils import write_json
from dgh_avatar.train.checkpoint import export_for_inference
p3 = sys.argv[1]
path = "dgh_avatar/checkpoints/stage1_record.json"
rec = json.load(open(path))
spec = {"grooms": {}}
for g, work in (("straight", "runs/stage1_cpu"), ("ponytail", "runs/stage1_pony")):
    export_for_inference(f"{p3}/{g}_coarse.pt", f"dgh_avatar/checkpoints/stage1_{g}_coarse.pt", keep_canonical=True)
    export_for_inference(f"{p3}/{g}_fine.pt", f"dgh_avatar/checkpoints/stage1_{g}_fine.pt", keep_canonical=False)
    for v in ("coarse", "coarse_nosdf", "fine", "fine_noatt"):
        rec["grooms"][g][f"{v}_phase3"] = json.load(open(f"{p3}/{g}_{v}.json"))
    rec["grooms"][g]["phase3"] = {"date": time.strftime("%Y-%m-%d"), "work": p3,
                                  "note": "coarse and coarse_nosdf continue their phase-1 runs; fine and fine_noatt continue "
                                          "their phase-2 runs on the new coarse model (scripts/ship_stage1.sh phase 3); the "
                                          "shipped checkpoints are coarse_phase3 and fine_phase3"}
    spec["grooms"][g] = {"data": f"{work}/data_{g}", "split": "test", "coarse": f"{p3}/{g}_coarse.pt",
                         "fine": f"{p3}/{g}_fine.pt", "coarse_no_sdf": f"{p3}/{g}_coarse_nosdf.pt",
                         "fine_no_attention": f"{p3}/{g}_fine_noatt.pt"}
write_json(path, rec, indent=1)
print("exported the phase-3 coarse and fine models and updated", path)
write_json("results/deformation_spec.json", spec, indent=1)
PYEOF
OMP_NUM_THREADS=2 NUMBA_NUM_THREADS=2 "$PY" -m dgh_avatar.train.cli eval deformation --spec results/deformation_spec.json \
  --max-sequences "$EVAL_SEQUENCES" --max-frames "$EVAL_FRAMES" --out results --json results/deformation.json --seed 0 \
  --command-note "scripts/ship_stage1.sh (EVAL_SEQUENCES=$EVAL_SEQUENCES EVAL_FRAMES=$EVAL_FRAMES)"
