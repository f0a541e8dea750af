#!/usr/bin/env bash
# Trains the shipped Stage II appearance checkpoint (cpu preset) for one toy groom (GROOM=straight,
# the default, or GROOM=ponytail), the two ablations and the two baselines with the same step budget,
# and writes the evaluation of every groom trained so far (results/appearance.{json,md},
# results/appearance_strip.png; per groom and averaged). GROOM=curly (an experiment, not shipped:
# the high-curvature case for the curvature blending) is run with its own outputs:
#   GROOM=curly TOTAL_STEPS=4500 SHIP=runs/stage2_curly/ship RESULTS=runs/stage2_curly/results scripts/train_stage2_cpu.sh
# (geometry runs/stage1_curly/data_curly, written when missing; ~40 min on 2 cores in session 12),
# whose report is results/appearance_curly.{json,md} and results/appearance_curly_strip.png.
#
#   1. appearance dataset: strand ground-truth renders (256^2, white background, no body) of the
#      groom's XPBD motion from a geometry dataset (GEOMETRY; default for straight
#      /work/data/geo_cpu_small, for ponytail runs/stage1_pony/data_ponytail, both 1000 strands x 24
#      vertices; written here when missing): FRAMES training frames spread over its train sequences x 24 rig views, TEST_FRAMES
#      frames of its first held-out sequence from a rising orbit (novel views).
#      Without GEOMETRY the motion is simulated here (`dgh dataset appearance --style $GROOM`).
#   2. five trainings, STEPS steps each, in two parallel lanes (one core each):
#      full, no_blend | no_tangent_blend, gs3d, haircut
#      With TOTAL_STEPS > STEPS, all five then continue to TOTAL_STEPS in a second cycle of the
#      learning-rate schedule (the rate restarts at 0.3x its first start value and decays to 0.1x of
#      that over the new steps); the STEPS-step checkpoints are kept in $WORK/cycle1/. The shipped models were made
#      with STEPS=3000 TOTAL_STEPS=4500 (session 6; the first cycle in session 4).
#   3. exports the full model without optimiser state to dgh_avatar/checkpoints/appearance_$GROOM.pt
#      and its entry in dgh_avatar/checkpoints/appearance_record.json (how it was made, per groom)
#   4. `dgh eval appearance` on the test split (unseen motion, novel views) of every groom whose five
#      runs exist (straight: runs/stage2_cpu, ponytail: runs/stage2_pony)
#
# Resumable: rerun after a kill; the dataset and the trainings continue where they stopped.
# Time on these 2 cores: dataset ~2 min; steps (one core each) took 0.50-0.54 s (neural) and 0.16-0.19 s
# (baselines) in session 6's second cycle, with the two lanes beside Stage I jobs (before --threads also
# bound numba's pool, crowded runs were up to 10x slower); evaluation ~5 min; the second cycle
# (1500 steps) took 26 min per groom.  Quick smoke run: QUICK=1 scripts/train_stage2_cpu.sh
set -euo pipefail
source "$(dirname "$0")/_paths.sh"
caller_paths PY WORK SHIP RESULTS GEOMETRY DATA  # the paths you give are relative to your working directory, the defaults to the repository
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
GROOM=${GROOM:-straight}
case "$GROOM" in
  straight) DEFAULT_WORK=runs/stage2_cpu; DEFAULT_GEOMETRY=/work/data/geo_cpu_small ;;
  ponytail) DEFAULT_WORK=runs/stage2_pony; DEFAULT_GEOMETRY=runs/stage1_pony/data_ponytail ;;
  curly) DEFAULT_WORK=runs/stage2_curly; DEFAULT_GEOMETRY=runs/stage1_curly/data_curly ;;
  *) echo "GROOM must be straight, ponytail or curly, got $GROOM" >&2; exit 2 ;;
esac
WORK=${WORK:-$DEFAULT_WORK}
SHIP=${SHIP:-dgh_avatar/checkpoints}
RESULTS=${RESULTS:-results}
GEOMETRY=${GEOMETRY:-$DEFAULT_GEOMETRY}
SEED=${SEED:-0}
if [ "${QUICK:-0}" = 1 ]; then
  FRAMES=${FRAMES:-4}; TEST_FRAMES=${TEST_FRAMES:-3}; STEPS=${STEPS:-6}; RES=${RES:-64}
  WORK=${WORK}_quick; SHIP=$WORK/ship; RESULTS=$WORK/results
else
  FRAMES=${FRAMES:-60}; TEST_FRAMES=${TEST_FRAMES:-40}; STEPS=${STEPS:-3000}; RES=${RES:-256}
fi
TOTAL_STEPS=${TOTAL_STEPS:-$STEPS}
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
mkdir -p "$WORK" "$SHIP" "$RESULTS"
DATA=${DATA:-$WORK/data_$GROOM}
dgh() { "$PY" -c 'import sys; from dgh_avatar.cli import main; sys.argv[0] = "dgh"; sys.exit(main())' "$@"; }

if [ ! -d "$GEOMETRY" ] && [ "${QUICK:-0}" != 1 ]; then
  # a fresh machine: write the geometry source with the settings both shipped datasets were made
  # with (cpu preset, 1000 strands x 24, 30 sequences x 60 frames, seed 0: ~2 min on 2 cores)
  echo "== $(date -u +%H:%M:%S) geometry dataset (missing) -> $GEOMETRY"
  NUMBA_NUM_THREADS=1 dgh dataset geometry --preset cpu --style "$GROOM" --strands 1000 --vertices 24 --sequences 30 \
    --frames 60 --seed 0 --workers 2 --quiet --out "$GEOMETRY"
fi
echo "== $(date -u +%H:%M:%S) appearance dataset -> $DATA"
if [ -d "$GEOMETRY" ]; then
  NUMBA_NUM_THREADS=2 dgh dataset appearance --out "$DATA" --preset cpu --geometry "$GEOMETRY" --frames "$FRAMES" \
    --test-frames "$TEST_FRAMES" --resolution "$RES" --body-mode none --seed "$SEED"
else
  NUMBA_NUM_THREADS=2 dgh dataset appearance --out "$DATA" --preset cpu --style "$GROOM" --strands 1000 --vertices 24 \
    --frames "$FRAMES" --test-frames "$TEST_FRAMES" --resolution "$RES" --body-mode none --seed "$SEED"
fi

train() {  # method [steps flags...]: the first cycle, or continue to more steps
  local m=$1 steps=${2:-$STEPS}; shift; [ $# -gt 0 ] && shift
  dgh train appearance --data "$DATA" --method "$m" --preset cpu --steps "$steps" --seed "$SEED" --threads 1 --quiet \
    --out "$WORK/$m.pt" --json "$WORK/$m.train.json" "$@"
}
lanes() {  # trainer log-suffix: the five methods in two lanes (one core each)
  local fn=$1 sfx=$2
  ( $fn full && $fn no_blend ) > "$WORK/lane_a$sfx.log" 2>&1 &
  local A=$!
  ( $fn no_tangent_blend && $fn gs3d && $fn haircut ) > "$WORK/lane_b$sfx.log" 2>&1 &
  local B=$!
  wait $A || { echo "lane A failed, see $WORK/lane_a$sfx.log"; tail -20 "$WORK/lane_a$sfx.log"; exit 1; }
  wait $B || { echo "lane B failed, see $WORK/lane_b$sfx.log"; tail -20 "$WORK/lane_b$sfx.log"; exit 1; }
  cat "$WORK/lane_a$sfx.log" "$WORK/lane_b$sfx.log" | grep -E "^appearance" || true
}
echo "== $(date -u +%H:%M:%S) training full, no_blend | no_tangent_blend, gs3d, haircut ($STEPS steps each; a no-op when done)"
lanes train ""
if [ "$TOTAL_STEPS" -gt "$STEPS" ]; then
  echo "== $(date -u +%H:%M:%S) second cycle: all five continue to $TOTAL_STEPS steps (rate restarts at 0.3x, decays to 0.1x)"
  mkdir -p "$WORK/cycle1"
  for m in full no_blend no_tangent_blend gs3d haircut; do  # keep the first cycle's models (once)
    [ -f "$WORK/cycle1/$m.pt" ] || cp "$WORK/$m.pt" "$WORK/$m.train.json" "$WORK/$m.metrics.jsonl" "$WORK/cycle1/"
  done
  # the second cycle starts at 0.3x the first one's start rates (D 3e-3 -> 1e-3, per-Gaussian 5e-3 -> 1.5e-3),
  # a rate the first cycle passed through stably: restarting at the full rate diverged (measured: the
  # straight groom's full model fell from 26.2 to 15.7 dB training PSNR within 100 steps)
  more() { train "$1" "$TOTAL_STEPS" --lr 1e-3 --lr-per-gaussian 1.5e-3 --lr-final-ratio 0.1 --lr-decay-start "$STEPS"; }
  lanes more 2
fi

echo "== $(date -u +%H:%M:%S) export -> $SHIP/appearance_$GROOM.pt"
"$PY" - "$WORK" "$SHIP" "$DATA" "$TOTAL_STEPS" "$SEED" "$GROOM" "$STEPS" <<'EOF'
import json, subprocess, sys, time
from pathlib import Path
from dgh_avatar.io_utils import atomic_write
from dgh_avatar.train.appearance import export_appearance, load_appearance_checkpoint
work, ship, data, steps, seed, groom = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
first_cycle = int(sys.argv[7])
man = json.loads((Path(data) / "manifest.json").read_text())
try:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip() or None
except OSError:
    commit = None
runs = {}
for m in ("full", "no_blend", "no_tangent_blend", "gs3d", "haircut"):
    info = json.loads((work / f"{m}.train.json").read_text())
    runs[m] = {"steps": info["steps"], "seconds_per_step": info["seconds_per_step"], "last": info["last"],
               "parameters": info["parameters"], "lpips_used": info["lpips"]}
record = {"made_by": f"GROOM={groom} scripts/train_stage2_cpu.sh", "groom": groom, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
          "git_commit": commit, "seed": seed, "preset": "cpu", "method": "full", "steps": steps,
          "schedule": ("exponential decay to 0.1x" if steps == first_cycle else
                       f"exponential decay to 0.1x over steps 0-{first_cycle}, then a second cycle: the rate restarts "
                       f"at 0.3x the first start and decays to 0.1x of that over steps {first_cycle}-{steps}"),
          "dataset": {"path": data, "fingerprint": man["fingerprint"], "info": man.get("info"), "strands": man["strands"],
                      "vertices": man["vertices"], "splits": {k: {kk: v[kk] for kk in ("frames", "views", "images", "resolution")}
                                                              for k, v in man["splits"].items()},
                      "body": man["body"], "config": man["config"]},
          "runs": runs}
out = export_appearance(work / "full.pt", ship / f"appearance_{groom}.pt", record=record)
rec_path = ship / "appearance_record.json"
records = json.loads(rec_path.read_text()) if rec_path.exists() else {}
if "made_by" in records:  # the first format held the straight groom's record alone
    records = {"straight": records}
records[groom] = record
with atomic_write(rec_path) as tmp:
    tmp.write_text(json.dumps(records, indent=1))
print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and the {groom!r} entry of {rec_path}")
EOF

echo "== $(date -u +%H:%M:%S) evaluation -> $RESULTS"
# every groom whose five runs exist (their default work folders, or this run's WORK for this groom)
SPEC=$WORK/eval_spec.json
EVALUATED=$("$PY" - "$SPEC" "$GROOM" "$WORK" "$DATA" <<'EOF'
import json, sys
from pathlib import Path
spec_path, groom, work, data = sys.argv[1:5]
methods = ("full", "no_blend", "no_tangent_blend", "gs3d", "haircut")
# the shipped demo grooms are reported together; another groom (curly) is reported alone
places = {"straight": ("runs/stage2_cpu", "runs/stage2_cpu/data_straight"),
          "ponytail": ("runs/stage2_pony", "runs/stage2_pony/data_ponytail")}
if groom not in places:
    places = {}
places[groom] = (work, data)
grooms = {}
for g, (w, d) in places.items():
    if all((Path(w) / f"{m}.pt").exists() for m in methods) and (Path(d) / "manifest.json").exists():
        grooms[g] = {"data": d, "checkpoints": {m: f"{w}/{m}.pt" for m in methods}}
Path(spec_path).write_text(json.dumps({"grooms": grooms}, indent=1))
print(" ".join(grooms))
EOF
)
echo "evaluating $EVALUATED"
note=""
outs=""; [ "$RESULTS" = results ] || outs="SHIP=$SHIP RESULTS=$RESULTS "
for g in $EVALUATED; do note+="${note:+, then }GROOM=$g ${outs}scripts/train_stage2_cpu.sh"; done
NUMBA_NUM_THREADS=2 dgh eval appearance --spec "$SPEC" --out "$RESULTS" --threads 2 --quiet \
  --command-note "$note (STEPS=$STEPS TOTAL_STEPS=$TOTAL_STEPS FRAMES=$FRAMES TEST_FRAMES=$TEST_FRAMES SEED=$SEED; each run evaluates every groom trained so far)"
echo "== $(date -u +%H:%M:%S) done"
