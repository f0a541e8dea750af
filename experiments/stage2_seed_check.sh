#!/usr/bin/env bash
# Are Stage II's ablation gaps (results/appearance.md: no_blend 0.14-0.28 dB above full, full
# 0.04 dB above no_tangent_blend, averaged over the grooms) larger than the spread between training seeds? Retrains METHODS
# (default `full no_blend`; the ablation table needs `full no_blend no_tangent_blend`) of one groom
# with another SEED on the shipped dataset and the shipped two-cycle schedule
# (scripts/train_stage2_cpu.sh: STEPS=3000, TOTAL_STEPS=4500), in LANES lanes (default 2) of one core each, then
# evaluates them on the test split into $WORK/results (the shipped results are not touched).
# A pair took ~35 min (straight) and ~18 min (ponytail) on 2 cores (session 9); two ponytail seeds of
# all three ablations side by side (LANES=1 each) took 98 min with a third job on the cores (session 10);
# one straight seed of all three (LANES=2) took 39-53 min, evaluation included, beside other jobs (session 11).
# Two curly seeds of all three side by side (LANES=1 each) took 68 min, evaluation included (session 12).
# experiments/stage2_seed_table.py gathers several seeds into results/appearance_seeds.{json,md}.
#
#   GROOM=straight SEED=1 experiments/stage2_seed_check.sh
#   GROOM=ponytail SEED=2 METHODS="full no_blend no_tangent_blend" experiments/stage2_seed_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
GROOM=${GROOM:-straight}
SEED=${SEED:-1}
case "$GROOM" in
  straight) DATA=${DATA:-runs/stage2_cpu/data_straight} ;;
  ponytail) DATA=${DATA:-runs/stage2_pony/data_ponytail} ;;
  curly) DATA=${DATA:-runs/stage2_curly/data_curly} ;;
  *) echo "GROOM must be straight, ponytail or curly, got $GROOM" >&2; exit 2 ;;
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
METHODS=(${METHODS:-full no_blend})
LANES=${LANES:-2}  # parallel trainings (1: when two seeds run side by side on the 2 cores)
lane() {  # lane index: every LANES-th method of METHODS, one after the other
  local i
  for ((i = $1; i < ${#METHODS[@]}; i += LANES)); do run "${METHODS[$i]}" > "$WORK/${METHODS[$i]}.log" 2>&1 || return 1; done
}
pids=()
for ((l = 0; l < LANES; l++)); do lane "$l" & pids+=($!); done
for p in "${pids[@]}"; do wait "$p" || { echo "a training failed, see $WORK/*.log" >&2; exit 1; }; done
evals=()
for m in "${METHODS[@]}"; do evals+=("--${m//_/-}" "$WORK/$m.pt"); done
NUMBA_NUM_THREADS=2 OMP_NUM_THREADS=2 dgh eval appearance --data "$DATA" --name "$GROOM" "${evals[@]}" \
  --out "$WORK/results" --json "$WORK/results/appearance.json" --quiet
grep -E "Differences|full_minus" "$WORK/results/appearance.md" || true
