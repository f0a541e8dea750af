#!/usr/bin/env bash
# Train Stage I hair dynamics for a new groom from scratch, with the project's own tools only:
# groom -> XPBD simulation dataset -> coarse model -> fine model -> evaluation -> animation.
#
#   bash examples/train_new_groom.sh [WORK_DIR]              # toy size: 4-21 min on a busy 2-core machine (below)
#   PRESET=cpu SEQUENCES=100 FRAMES=100 STRANDS=2000 STEPS=3000 bash examples/train_new_groom.sh runs/mygroom
#
# Bring your own groom with GROOM=path/to/file.hair (GROOM_SCALE=0.001 for millimetres); it must sit
# on the toy avatar's head (see `dgh groom info` and adapters.avatar.fit_groom_to_head), or give
# your body with BODY=body.npz. Every step resumes when rerun with the same WORK_DIR.
#
# Time at the defaults (toy preset, 300 strands, 8 sequences x 30 frames, 300 steps), measured on the
# project's 2-core machine shared with other jobs (session 30, run with nice -n 10; the stage lines carry
# the load average):
#   load 7-9:    252 s = 4.2 min (data 28 s, coarse 62 s at 0.18 s/step, fine 113 s at 0.34 s/step,
#                evaluation 22 s, animation 12 s); 159 CPU-seconds in all (user 147 + sys 12), so an idle
#                machine should need about 1.5-3 min (estimated from the CPU time, not measured idle)
#   load 16-25:  1256 s = 21 min (data 2.3 min, coarse 4.9 min at 0.81 s/step, fine 10 min at 1.9 s/step,
#                evaluation 1.5 min, animation 0.5 min)
#   load 12-14:  1031 s = 17 min (re-measured later, nice -n 15: data 35 s, coarse 0.45 s/step, fine 1.25 s/step,
#                animation set-up 2 min); 140 CPU-seconds (user 130 + sys 10)
# Both runs gave the same models. At these settings the coarse model beats rigid hair (held-out L2 0.64x
# rigid) but the full model does not (1.19x): 300 fine steps are too few; raise STEPS (and the data) for a
# model worth animating (the second command line above is the shipped checkpoints' scale: hours).
# WORK_DIR, GROOM and BODY are relative to the folder you run this from (the default WORK_DIR:
# ./runs/new_groom there).
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
DGH=${DGH:-$REPO/.venv/bin/dgh}
WORK=${1:-runs/new_groom}
PRESET=${PRESET:-toy}
STYLE=${STYLE:-wavy}
STRANDS=${STRANDS:-300}
SEQUENCES=${SEQUENCES:-8}
FRAMES=${FRAMES:-30}
STEPS=${STEPS:-300}
mkdir -p "$WORK"
if [ -n "${GROOM:-}" ]; then
  groom_args=(--groom "$GROOM" --groom-scale "${GROOM_SCALE:-1}")
else
  "$DGH" groom make --style "$STYLE" --strands "$STRANDS" --vertices 16 --out "$WORK/groom.npz"
  groom_args=(--groom "$WORK/groom.npz")
fi
body_args=(); [ -n "${BODY:-}" ] && body_args=(--body "$BODY")
echo "== 1. simulate the training data (XPBD, random head motions)"
"$DGH" dataset geometry --preset "$PRESET" "${groom_args[@]}" "${body_args[@]}" --strands "$STRANDS" \
  --sequences "$SEQUENCES" --frames "$FRAMES" --out "$WORK/data" --json "$WORK/data.json"
echo "== 2. coarse model (displacement from the rigidly moved groom)"
"$DGH" train coarse --data "$WORK/data" --preset "$PRESET" --steps "$STEPS" --out "$WORK/coarse.pt" --json "$WORK/coarse.json"
echo "== 3. fine model (per-frame flow with cross-attention, recurrent)"
"$DGH" train fine --data "$WORK/data" --preset "$PRESET" --steps "$STEPS" --coarse "$WORK/coarse.pt" --out "$WORK/fine.pt" --json "$WORK/fine.json"
echo "== 4. evaluation on the held-out sequences"
"$DGH" eval deformation --data "$WORK/data" --coarse "$WORK/coarse.pt" --fine "$WORK/fine.pt" --out "$WORK/eval" --json "$WORK/eval.json"
echo "== 5. animate the new hair on the toy avatar"
"$DGH" animate --coarse "$WORK/coarse.pt" --fine "$WORK/fine.pt" --frames "$FRAMES" --out "$WORK/animation"
echo "done: $WORK/eval.json, $WORK/animation/video.mp4"
