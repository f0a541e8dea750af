#!/usr/bin/env bash
# Is Stage II's ablation gap (no_blend 0.14-0.28 dB above full in results/appearance.md) larger
# than the spread between training seeds? Retrains `full` and `no_blend` of one groom with another
# SEED on the shipped dataset and the shipped two-cycle schedule (scripts/train_stage2_cpu.sh:
# STEPS=3000, TOTAL_STEPS=4500), one core each, then evaluates the pair on the test split into
# $WORK/results (the shipped results are not touched). ~40 min on 2 cores (session 9).
#
#   GROOM=straight SEED=1 scripts/stage2_seed_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
GROOM=${GROOM:-straight}
SEED=${SEED:-1}
case "$GROOM" in
  straight) DATA=${DATA:-runs/stage2_cpu/data_straight} ;;
  ponytail) DATA=${DATA:-runs/stage2_pony/data_ponytail} ;;
  *) echo "GROOM must be straight or ponytail, got $GROOM" >&2; exit 2 ;;
esac
[ -f "$DATA/manifest.json" ] || { echo "$DATA: no appearance dataset (make it with GROOM=$GROOM scripts/train_stage2_cpu.sh)" >&2; exit 2; }
WORK=${WORK:-runs/stage2_seed${SEED}_$GROOM}
mkdir -p "$WORK"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
dgh() { "$PY" -c 'import sys; from dgh_avatar.cli import main; sys.argv[0] = "dgh"; sys.exit(main())' "$@"; }
run() {  # method: the two cycles of train_stage2_cpu.sh (resumable)
  local m=$1 common=(--data "$DATA" --method "$1" --preset cpu --seed "$SEED" --threads 1 --quiet --out "$WORK/$1.pt" --json "$WORK/$1.train.json")
  dgh train appearance "${common[@]}" --steps 3000
  dgh train appearance "${common[@]}" --steps 4500 --lr 1e-3 --lr-per-gaussian 1.5e-3 --lr-final-ratio 0.1 --lr-decay-start 3000
}
run full > "$WORK/full.log" 2>&1 &
A=$!
run no_blend > "$WORK/no_blend.log" 2>&1 &
B=$!
wait $A || { tail -20 "$WORK/full.log"; exit 1; }
wait $B || { tail -20 "$WORK/no_blend.log"; exit 1; }
NUMBA_NUM_THREADS=2 OMP_NUM_THREADS=2 dgh eval appearance --data "$DATA" --name "$GROOM" --full "$WORK/full.pt" \
  --no-blend "$WORK/no_blend.pt" --out "$WORK/results" --json "$WORK/results/appearance.json" --quiet
grep -E "Differences|full_minus" "$WORK/results/appearance.md" || true
