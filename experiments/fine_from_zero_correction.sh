#!/usr/bin/env bash
# An experiment of session 14 (docs/experiments.md, "Stage I: how the shipped models were trained"):
# the phase-10 fine models with their correction zeroed (checkpoint.without_correction: the run
# starts exactly as the coarse model), D* given 16 frames of head motion, trained on the phase-10
# coarse anchors; then the same from the copy without attention. Needs the phase-10 runs
# (FROM_PHASE=10 scripts/ship_stage1.sh) and the datasets of phases 1 and 5.
#   usage: experiments/fine_from_zero_correction.sh GROOM STEPS [OUT_DIR]     (GROOM: straight | ponytail)
# Then evaluate, e.g.:
#   dgh eval deformation --data runs/stage1_pony/data_ponytail --name ponytail \
#     --coarse runs/stage1_p10/ponytail_coarse.pt --fine OUT_DIR/ponytail_fine_at300.pt --max-sequences 2 --max-frames 40
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
g=$1; steps=$2; D=${3:-runs/s14}; P10=${P10:-runs/stage1_p10}
mkdir -p "$D"
if [ "$g" = ponytail ]; then data=(--data runs/stage1_pony/data_ponytail --extra-data runs/stage1_pony/data_ponytail_more)
else data=(--data runs/stage1_cpu/data_straight); fi
[ -f "$D/${g}_zc_src.pt" ] || "$PY" -c 'import sys; from dgh_avatar.train.checkpoint import without_correction as w; w(sys.argv[1], sys.argv[2])' \
  "$P10/${g}_fine.pt" "$D/${g}_zc_src.pt"
[ -f "$D/${g}_zc_src_noatt.pt" ] || "$PY" -c 'import sys; from dgh_avatar.train.checkpoint import without_attention as w; w(sys.argv[1], sys.argv[2])' \
  "$D/${g}_zc_src.pt" "$D/${g}_zc_src_noatt.pt"
for v in fine fine_noatt; do
  src=$D/${g}_zc_src.pt; extra=()
  if [ "$v" = fine_noatt ]; then src=$D/${g}_zc_src_noatt.pt; extra=(--no-attention); fi
  init=(); [ -f "$D/${g}_$v.pt" ] || init=(--init-from "$src")
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train fine --out "$D/${g}_$v.pt" "${init[@]}" --steps "$steps" --preset cpu \
    --seed 0 --threads 1 --quiet --json "$D/${g}_$v.json" "${data[@]}" --coarse "$P10/${g}_coarse.pt" \
    --rollout-probability 0.75 --rollout-length 40 --input-noise 3 --motion-history 16 --lr 1e-4 "${extra[@]}"
  cp "$D/${g}_$v.pt" "$D/${g}_${v}_at$steps.pt"
done
