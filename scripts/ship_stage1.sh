#!/usr/bin/env bash
# How the shipped Stage I checkpoints (dgh_avatar/checkpoints/stage1_*) and their evaluation
# (results/deformation.{json,md}, results/deformation_flow.png) were made, on the 2-core CPU machine
# over the project's working sessions:
#   phase 1: a straight groom at the cpu preset's full data size, a ponytail on a smaller dataset
#            (1000 strands, 30 sequences x 60 frames) and fewer steps (scripts/train_stage1_cpu.sh:
#            coarse, coarse without SDF loss, fine and fine without attention, teacher-forced);
#   phase 2: both fine models of each groom (with and without attention, the same recipe) continue
#            their phase-1 runs (copied to runs/stage1_roll) with self-rollout chains
#            (rollout_probability 0.75, chains of up to 40 frames, input noise 3): the phase-1 fine
#            models drifted on their own outputs (exposure bias; see dgh_avatar/train/stage1.py);
#   phase 3: the coarse models were still improving when phase 1 stopped (held-out L2 of the straight
#            coarse model: 0.0317 at 1200 steps, 0.0281 at 1800; its noisy training loss hid it), so both coarse models of
#            each groom (with and without SDF loss) continue their runs (copied to runs/stage1_p3)
#            for P3_COARSE_STEPS_<groom> steps in all, and both fine models continue their phase-2 runs on the new coarse
#            model's anchors (same chain recipe) for P3_FINE_STEPS_<groom> steps in all. The straight
#            coarse models go 1200 -> 1800 steps (session 4); the ponytail's, stopped at 600 while their
#            training loss was still falling steeply, go 600 -> 1500 (session 5; P3_GROOMS=ponytail ran
#            only that groom's phase 3, the straight one being done);
#   phase 4: the ponytail's held-out coarse L2 went 0.0395 -> 0.0363 from 600 to 1500 steps and its
#            training loss was still falling, so its coarse models continue again (copied to
#            runs/stage1_p4) to P4_COARSE_STEPS_ponytail with the learning rate decaying
#            exponentially to 0.1x over the new steps (1e-4 -> 1e-5), and its fine models continue
#            their phase-3 runs on those anchors (same chain recipe);
#   phase 5: phase 4 saturated (held-out coarse L2 0.0362) while the training loss kept falling
#            (0.20x -> 0.18x rigid): the ponytail was data-limited (27 training sequences x 60
#            frames, against the straight groom's 81 x 100). A second folder, data_ponytail_more,
#            adds P5_MORE_SEQUENCES training sequences of the same groom (ids 30..; new motions, the
#            test split untouched), and all four models continue their phase-4 runs (copied to
#            runs/stage1_p5) on both folders (`--extra-data`): coarse to P5_COARSE_STEPS_ponytail
#            with the learning rate restarting at 1e-4 and decaying to 0.1x over the new steps, fine
#            to P5_FINE_STEPS_ponytail on the new anchors (same chain recipe);
#   phase 6: the straight groom's coarse models do not overfit (training point MSE 0.37x the rigid
#            baseline's from 1200 to 1800 steps at a constant rate, i.e. RMS ~0.6x, level with the
#            held-out L2 0.59x), so they continue their phase-3 runs (copied to runs/stage1_p6) to
#            P6_COARSE_STEPS_straight with the learning rate decaying to 0.1x over the new steps,
#            and its fine models their phase-3 runs on those anchors (same chain recipe);
#   phase 7 (session 7): the fine stage added little (full L2 0.0300 against coarse 0.0307) and a
#            pose-space linear fit gained 12% / 22% (straight / ponytail; a diagnostic since folded into the `linear_motion` reference of `dgh eval deformation --linear-baseline`) from the head's recent motion,
#            which D* never saw (H^t only). Both fine models of the P7_GROOMS start new runs in
#            runs/stage1_p7 from their shipped weights (--init-from) with P7_MOTION frames of head
#            motion as an extra input (--motion-history; zero-initialised, so they start as the
#            shipped models) for P7_FINE_STEPS steps on the same anchors, rate 1e-4 decaying to 0.1x.
#            Ponytail full model: held-out L2 0.0341 -> 0.0328 (all 3 test sequences x 60 frames:
#            0.0408 -> 0.0396). The straight groom's was worse (0.0260 -> 0.0269; kept in
#            runs/s7_motion, not shipped), so P7_GROOMS is the ponytail only;
#   phase 8 (session 8): M alone fitted worse with 2 poses per step than with many (a diagnostic:
#            M without volume features reached held-out L2 0.0289 at 3000 steps with 2 frames per
#            step, 0.0235 with every point from its own frame). Both coarse models of the P8_GROOMS
#            start new runs in runs/stage1_p8 from their shipped weights in the decoder stage
#            (--feature-pool: frozen U-Nets, their features cached for P8_POOL training frames, M on
#            P8_FRAMES of them per step) for P8_COARSE_STEPS steps at the constant rate 1e-4, and
#            both fine models continue their shipped runs on the new anchors for P8_FINE_STEPS more
#            steps (rate 1e-4 decaying to 0.1x over them; same chain recipe);
#   phase 9 (session 9): M was still optimisation-limited (its training L2 is as high as its
#            held-out L2, and a diagnostic with the rate decaying to 0.1x did worse than a constant
#            rate: 0.0252 vs 0.0235 at 3000 steps). The decoder step got ~3x cheaper
#            (volume.gather_features reads 8 corners per point from the float16 cache instead of
#            converting 64 whole frames), so both coarse models of the P9_GROOMS continue their
#            phase-8 runs (copied to runs/stage1_p9; the same pool, constant 1e-4) to
#            P9_COARSE_STEPS steps (the rate decaying to 0.1x from P9_DECAY_START), and both fine models continue their phase-8 runs on the new
#            anchors for P9_FINE_STEPS more steps (1e-4 decaying to 0.1x over them);
#   phase 10 (session 13): a per-point linear fit on the current pose plus the head's motion over
#            the last 16 frames reached 0.31x rigid on the ponytail where the pose alone reaches 0.61x
#            (the linear_motion reference of `dgh eval deformation --linear-baseline`), and M alone
#            gained 18% from the same input (experiments/mlp_pose_diversity.py --motion 16). The runs of
#            phases 1-9 are gone (only their exports were kept), so all four models of each of the
#            P10_GROOMS start from the phase-9 exports (the shipped files at commit P10_FROM_COMMIT,
#            extracted to runs/stage1_p10/from): coarse, a new decoder-stage run (--init-from; same
#            pool settings as phase 8) with P10_MOTION frames of head motion as an extra input of M
#            (--motion-history, zero-initialised) for P10_COARSE_STEPS steps at 1e-3 decaying to
#            1e-4; coarse_nosdf, the same run without the SDF loss (its U-Nets kept the loss of joint
#            training, so this ablates the loss in M's last stage); fine, the fine export resumed
#            (its scales, a fresh optimiser) for P10_FINE_STEPS steps on the new anchors (same chain
#            recipe, 1e-4 decaying to 0.1x); fine_noatt, the same fine export with its cross-attention
#            removed (dgh_avatar.train.checkpoint.without_attention: the exact function of the full
#            model with the attention's residual at zero), continued the same way with --no-attention
#            (phase 9's fine_noatt runs are gone). Ponytail coarse held-out L2 (experiments/coarse_heldout.py
#            --every 5): phase 9 0.0349, this recipe 0.0246, the same recipe without the motion input
#            0.0346;
# the last phase that trained a model gives its shipped checkpoint; then both grooms are evaluated
# on their held-out sequences (the first EVAL_SEQUENCES, first EVAL_FRAMES frames each).
# Resumable: rerun after a kill (FROM_PHASE=N skips phases 1..N-1 once they are done). Bigger budgets: raise the STEPS_* values.
set -euo pipefail
source "$(dirname "$0")/_paths.sh"
caller_paths PY ROLL  # the paths you give are relative to your working directory, the defaults to the repository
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
P4=${P4:-runs/stage1_p4}
P4_GROOMS=${P4_GROOMS:-ponytail}  # grooms with a phase 4 (their shipped models come from it)
P4_COARSE_STEPS_ponytail=${P4_COARSE_STEPS_ponytail:-2100}  # phase 3 ends at 1500
P4_FINE_STEPS_ponytail=${P4_FINE_STEPS_ponytail:-800}       # phase 3 ends at 700
P5=${P5:-runs/stage1_p5}
P5_GROOMS=${P5_GROOMS:-ponytail}  # grooms with a phase 5 (their shipped models come from it)
P5_MORE_SEQUENCES=${P5_MORE_SEQUENCES:-70}                  # the first folder has 30 (27 train)
P5_COARSE_STEPS_ponytail=${P5_COARSE_STEPS_ponytail:-3000}  # phase 4 ends at 2100
P5_FINE_STEPS_ponytail=${P5_FINE_STEPS_ponytail:-900}       # phase 4 ends at 800 (1100 was worse: full L2 0.0341 -> 0.0360)
P6=${P6:-runs/stage1_p6}
P6_GROOMS=${P6_GROOMS:-straight}  # grooms with a phase 6 (their shipped models come from it)
P6_COARSE_STEPS_straight=${P6_COARSE_STEPS_straight:-2400}  # phase 3 ends at 1800
P6_FINE_STEPS_straight=${P6_FINE_STEPS_straight:-1600}      # phase 3 ends at 1200
P7=${P7:-runs/stage1_p7}
P7_GROOMS=${P7_GROOMS:-ponytail}  # grooms whose shipped fine models come from phase 7 (straight: worse, see above)
P7_FINE_STEPS=${P7_FINE_STEPS:-600}
P7_MOTION=${P7_MOTION:-8}
P8=${P8:-runs/stage1_p8}
P8_GROOMS=${P8_GROOMS:-straight ponytail}  # grooms whose shipped models come from phase 8
P8_COARSE_STEPS=${P8_COARSE_STEPS:-2000}   # decoder-stage steps (a new run from the shipped coarse weights)
P8_POOL=${P8_POOL:-2000}                   # pooled training frames (about 2.6 MB each in memory)
P8_FRAMES=${P8_FRAMES:-64}                 # frames per decoder step (8192 points: 128 per frame)
P8_FINE_STEPS=${P8_FINE_STEPS:-200}        # new fine steps on the new anchors
P9=${P9:-runs/stage1_p9}
P9_GROOMS=${P9_GROOMS:-straight ponytail}  # grooms whose shipped models come from phase 9
P9_COARSE_STEPS=${P9_COARSE_STEPS:-10000}  # decoder-stage steps in all (phase 8 ends at 2000)
P9_DECAY_START=${P9_DECAY_START:-8000}     # constant 1e-4 up to here, then decaying to 1e-5 at P9_COARSE_STEPS
P9_FINE_STEPS=${P9_FINE_STEPS:-300}        # new fine steps on the new anchors
P10=${P10:-runs/stage1_p10}
P10_GROOMS=${P10_GROOMS:-straight ponytail}  # grooms whose shipped models come from phase 10
P10_FROM_COMMIT=${P10_FROM_COMMIT:-0f1f6f9}  # the commit whose dgh_avatar/checkpoints hold the phase-9 exports
P10_MOTION=${P10_MOTION:-16}                 # frames of head motion M sees
P10_COARSE_STEPS=${P10_COARSE_STEPS:-3000}   # decoder-stage steps of the new coarse runs
P10_FINE_STEPS=${P10_FINE_STEPS:-300}        # fine steps on the new anchors
CHAINS=(--rollout-probability 0.75 --rollout-length 40 --input-noise 3)  # the self-rollout recipe of phases 2-4
finished() {  # json steps: the run's report says it reached the steps (a rerun would only overwrite it with a 0-step one)
  [ -f "$1" ] && "$PY" -c 'import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))["steps"] >= int(sys.argv[2]) else 1)' "$1" "$2"
}
cont() {  # from-folder to-folder groom variant kind steps flags...: copy a run once (its log continues too), then continue it
  local src=$1 dst=$2 g=$3 v=$4 kind=$5 steps=$6; shift 6
  if finished "$dst/${g}_${v}.json" "$steps"; then echo "done: $dst/${g}_${v}.pt"; return; fi
  if [ ! -f "$dst/${g}_${v}.pt" ]; then
    cp "$src/${g}_${v}.pt" "$dst/${g}_${v}.pt"
    cp "$src/${g}_${v}.metrics.jsonl" "$dst/${g}_${v}.metrics.jsonl"
  fi
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train "$kind" --out "$dst/${g}_${v}.pt" --steps "$steps" --preset cpu \
    --seed 0 --threads 1 --quiet --json "$dst/${g}_${v}.json" "$@"
}
work_of() { if [ "$1" = ponytail ]; then echo runs/stage1_pony; else echo runs/stage1_cpu; fi; }
data_of() {  # groom: sets data=(--data DIR [--extra-data MORE]), every training folder of the groom (phase 5 added one)
  data=(--data "$(work_of "$1")/data_$1")
  case " $P5_GROOMS " in *" $1 "*) data+=(--extra-data "$(work_of "$1")/data_${1}_more");; esac
}
EXTRA=()  # more training data for continue_groom (phase 5: --extra-data DIR)
continue_groom() {  # groom coarse-from fine-from to coarse-steps fine-steps coarse-flags...: phases 3-5
  local g=$1 cfrom=$2 ffrom=$3 dst=$4 cs=$5 fs=$6; shift 6
  local data; data="$(work_of "$g")/data_$g"
  cont "$cfrom" "$dst" "$g" coarse coarse "$cs" --data "$data" "${EXTRA[@]}" "$@" &
  cont "$cfrom" "$dst" "$g" coarse_nosdf coarse "$cs" --data "$data" "${EXTRA[@]}" --no-sdf "$@" &
  wait
  local fine=(--data "$data" "${EXTRA[@]}" --coarse "$dst/${g}_coarse.pt" "${CHAINS[@]}")  # fine models on the new anchors
  cont "$ffrom" "$dst" "$g" fine fine "$fs" "${fine[@]}" &
  cont "$ffrom" "$dst" "$g" fine_noatt fine "$fs" "${fine[@]}" --no-attention &
  wait
}
if [ "${FROM_PHASE:-1}" -le 2 ]; then  # FROM_PHASE=3 or 4 skips the finished phases (their reruns are slow no-ops)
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

if [ "${FROM_PHASE:-1}" -le 3 ]; then
echo "== phase 3: longer coarse training, fine models continued on its anchors -> $P3"
mkdir -p "$P3"
for g in $P3_GROOMS; do
  cs="P3_COARSE_STEPS_$g"; fs="P3_FINE_STEPS_$g"
  continue_groom "$g" "$(work_of "$g")" "$ROLL" "$P3" "${!cs}" "${!fs}"
done
fi  # FROM_PHASE

if [ "${FROM_PHASE:-1}" -le 4 ]; then
echo "== phase 4: the ponytail's coarse models with a decaying learning rate, fine models on their anchors -> $P4"
mkdir -p "$P4"
for g in $P4_GROOMS; do
  cs="P4_COARSE_STEPS_$g"; fs="P4_FINE_STEPS_$g"; c3="P3_COARSE_STEPS_$g"
  # constant up to the phase-3 end, then 1e-4 -> 1e-5
  continue_groom "$g" "$P3" "$P3" "$P4" "${!cs}" "${!fs}" --lr-final-ratio 0.1 --lr-decay-start "${!c3}"
done
fi  # FROM_PHASE

if [ "${FROM_PHASE:-1}" -le 5 ]; then
echo "== phase 5: more training sequences; the models continue on both folders -> $P5"
mkdir -p "$P5"
for g in $P5_GROOMS; do
  more="$(work_of "$g")/data_${g}_more"
  # the first folder's settings, with ids after its last one and no test split (python -c, not a
  # stdin script: the writer's worker processes are spawned); resumable, a no-op once complete
  NUMBA_NUM_THREADS=1 "$PY" -c '
import json, sys
from dgh_avatar.data.geometry import GeometryDataset, GeometryDatasetConfig, write_geometry_dataset
base, out, n = GeometryDataset(sys.argv[1]), sys.argv[2], int(sys.argv[3])
d = dict(base.manifest["config"], first_sequence=base.config.num_sequences, num_sequences=n, test_fraction=0.0)
print(json.dumps(write_geometry_dataset(out, GeometryDatasetConfig.from_dict(d), workers=2, progress=False)))
' "$(work_of "$g")/data_$g" "$more" "$P5_MORE_SEQUENCES"
  cs="P5_COARSE_STEPS_$g"; fs="P5_FINE_STEPS_$g"; c4="P4_COARSE_STEPS_$g"
  EXTRA=(--extra-data "$more")
  # the rate restarts at 1e-4 at the phase-4 end and decays to 1e-5 (the saved optimiser's rate is overridden)
  continue_groom "$g" "$P4" "$P4" "$P5" "${!cs}" "${!fs}" --lr-final-ratio 0.1 --lr-decay-start "${!c4}"
  EXTRA=()
done
fi  # FROM_PHASE

if [ "${FROM_PHASE:-1}" -le 6 ]; then
echo "== phase 6: the straight groom's coarse models with a decaying learning rate, fine models on their anchors -> $P6"
mkdir -p "$P6"
for g in $P6_GROOMS; do
  cs="P6_COARSE_STEPS_$g"; fs="P6_FINE_STEPS_$g"; c3="P3_COARSE_STEPS_$g"
  continue_groom "$g" "$P3" "$P3" "$P6" "${!cs}" "${!fs}" --lr-final-ratio 0.1 --lr-decay-start "${!c3}"
done
fi  # FROM_PHASE

final_of() {  # the folder of a groom's last coarse phase (the same choice as the export below)
  case " $P6_GROOMS " in *" $1 "*) echo "$P6"; return;; esac
  case " $P5_GROOMS " in *" $1 "*) echo "$P5"; return;; esac
  case " $P4_GROOMS " in *" $1 "*) echo "$P4"; return;; esac
  echo "$P3"
}
motion_run() {  # groom variant flags...: a new fine run with head motion, from the shipped phase's weights
  local g=$1 v=$2 src; src="$(final_of "$1")"; shift 2
  if finished "$P7/${g}_${v}.json" "$P7_FINE_STEPS"; then echo "done: $P7/${g}_${v}.pt"; return; fi
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train fine --out "$P7/${g}_${v}.pt" --init-from "$src/${g}_${v}.pt" \
    --coarse "$src/${g}_coarse.pt" --motion-history "$P7_MOTION" "${CHAINS[@]}" --steps "$P7_FINE_STEPS" --lr 1e-4 \
    --lr-final-ratio 0.1 --preset cpu --seed 0 --threads 1 --quiet --json "$P7/${g}_${v}.json" "$@"
}
if [ "${FROM_PHASE:-1}" -le 7 ]; then
echo "== phase 7: fine models with the head's motion as an extra input -> $P7"
mkdir -p "$P7"
for g in $P7_GROOMS; do
  data_of "$g"
  motion_run "$g" fine "${data[@]}" &
  motion_run "$g" fine_noatt "${data[@]}" --no-attention &
  wait
done
fi  # FROM_PHASE
fine_of() { case " $P7_GROOMS " in *" $1 "*) echo "$P7";; *) final_of "$1";; esac; }
fine_steps_of() { "$PY" -c 'import json, sys; print(json.load(open(sys.argv[1]))["steps"])' "$1"; }  # json -> steps
fine_continue() {  # from-folder to-folder groom more-steps: both fine models continue their from-folder runs
  local src=$1 dst=$2 g=$3 more=$4 done_steps motion=()  # on to-folder's coarse model, 1e-4 decaying to 0.1x
  data_of "$g"
  done_steps=$(fine_steps_of "$src/${g}_fine.json")
  case " $P7_GROOMS " in *" $g "*) motion=(--motion-history "$P7_MOTION");; esac
  local fine=("${data[@]}" --coarse "$dst/${g}_coarse.pt" "${CHAINS[@]}" "${motion[@]}" --lr 1e-4 --lr-final-ratio 0.1
              --lr-decay-start "$done_steps")
  cont "$src" "$dst" "$g" fine fine $((done_steps + more)) "${fine[@]}" &
  cont "$src" "$dst" "$g" fine_noatt fine $((done_steps + more)) "${fine[@]}" --no-attention &
  wait
}
decoder_run() {  # groom variant flags...: a new decoder-stage coarse run from the shipped coarse weights
  local g=$1 v=$2 src; src="$(final_of "$1")"; shift 2
  if finished "$P8/${g}_${v}.json" "$P8_COARSE_STEPS"; then echo "done: $P8/${g}_${v}.pt"; return; fi
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train coarse --out "$P8/${g}_${v}.pt" --init-from "$src/${g}_${v}.pt" \
    --feature-pool "$P8_POOL" --frames "$P8_FRAMES" --points 8192 --steps "$P8_COARSE_STEPS" --lr 1e-4 --preset cpu \
    --seed 0 --threads 1 --quiet --json "$P8/${g}_${v}.json" "$@"
}
if [ "${FROM_PHASE:-1}" -le 8 ]; then
echo "== phase 8: decoder stage for the coarse models, fine models continued on their anchors -> $P8"
mkdir -p "$P8"
# memory: the straight groom's data (~5 GB) and pool (~5 GB) beside the ponytail's, one coarse variant at a time
for v in coarse coarse_nosdf; do
  flags=(); [ "$v" = coarse_nosdf ] && flags=(--no-sdf)
  for g in $P8_GROOMS; do
    data_of "$g"
    decoder_run "$g" "$v" "${data[@]}" "${flags[@]}" &
  done
  wait
done
for g in $P8_GROOMS; do fine_continue "$(fine_of "$g")" "$P8" "$g" "$P8_FINE_STEPS"; done
fi  # FROM_PHASE
if [ "${FROM_PHASE:-1}" -le 9 ]; then
echo "== phase 9: longer decoder stage (cheaper steps), fine models continued on their anchors -> $P9"
mkdir -p "$P9"
decoder=(--feature-pool "$P8_POOL" --frames "$P8_FRAMES" --points 8192 --lr 1e-4  # phase 8's decoder settings
         --lr-final-ratio 0.1 --lr-decay-start "$P9_DECAY_START")
for g in $P9_GROOMS; do  # one lane per groom (memory: never two straight pools at once), both variants in turn
  data_of "$g"
  ( cont "$P8" "$P9" "$g" coarse coarse "$P9_COARSE_STEPS" "${data[@]}" "${decoder[@]}" &&
    cont "$P8" "$P9" "$g" coarse_nosdf coarse "$P9_COARSE_STEPS" "${data[@]}" "${decoder[@]}" --no-sdf ) &
done
wait
for g in $P9_GROOMS; do fine_continue "$P8" "$P9" "$g" "$P9_FINE_STEPS"; done
fi  # FROM_PHASE
if [ "${FROM_PHASE:-1}" -le 10 ]; then
echo "== phase 10: head motion as an input of the coarse model, from the phase-9 exports -> $P10"
mkdir -p "$P10/from"
for g in $P10_GROOMS; do
  data_of "$g"
  for d in "${data[@]}"; do  # the datasets of phases 1 and 5 (FROM_PHASE skips their writers)
    case "$d" in --*) ;; *) [ -f "$d/manifest.json" ] || { echo "phase 10 needs $d: run phases 1 and 5 (or their dataset commands) first" >&2; exit 2; };; esac
  done
  for v in coarse fine; do  # the phase-9 exports: made from this run's phase 9 when it is here, else taken from git
    [ -s "$P10/from/${g}_$v.pt" ] && continue
    if [ -f "$P9/${g}_$v.pt" ]; then
      "$PY" -c 'import sys; from dgh_avatar.train.checkpoint import export_for_inference as e; e(sys.argv[1], sys.argv[2], keep_canonical=sys.argv[3] == "coarse")' \
        "$P9/${g}_$v.pt" "$P10/from/${g}_$v.pt" "$v"
    else
      git show "$P10_FROM_COMMIT:dgh_avatar/checkpoints/stage1_${g}_$v.pt" > "$P10/from/${g}_$v.pt"
    fi
  done
done
p10_coarse() {  # groom variant flags...: a decoder-stage run from the phase-9 coarse export, with the head-motion input
  local g=$1 v=$2; shift 2
  if finished "$P10/${g}_${v}.json" "$P10_COARSE_STEPS"; then echo "done: $P10/${g}_${v}.pt"; return; fi
  data_of "$g"
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train coarse --out "$P10/${g}_${v}.pt" --init-from "$P10/from/${g}_coarse.pt" \
    "${data[@]}" --feature-pool "$P8_POOL" --frames "$P8_FRAMES" --points 8192 --steps "$P10_COARSE_STEPS" --lr 1e-3 \
    --lr-final-ratio 0.1 --lr-decay-start 0 --preset cpu --seed 0 --threads 1 --quiet --json "$P10/${g}_${v}.json" \
    --motion-history "$P10_MOTION" "$@"
}
p10_fine() {  # groom variant flags...: the phase-9 fine export (fine_noatt: without its attention) resumed on the new anchors
  local g=$1 v=$2 done_steps motion=(); shift 2
  # '|| return 1': called from an && chain, where set -e does not stop the function
  done_steps=$("$PY" -c 'import sys, torch; print(torch.load(sys.argv[1], weights_only=True)["step"])' "$P10/from/${g}_fine.pt") || return 1
  if finished "$P10/${g}_${v}.json" $((done_steps + P10_FINE_STEPS)); then echo "done: $P10/${g}_${v}.pt"; return; fi
  if [ ! -f "$P10/${g}_${v}.pt" ]; then
    if [ "$v" = fine_noatt ]; then
      "$PY" -c 'import sys; from dgh_avatar.train.checkpoint import without_attention as w; w(sys.argv[1], sys.argv[2])' \
        "$P10/from/${g}_fine.pt" "$P10/${g}_${v}.pt" || return 1
    else
      cp "$P10/from/${g}_fine.pt" "$P10/${g}_${v}.pt" || return 1
    fi
  fi
  case " $P7_GROOMS " in *" $g "*) motion=(--motion-history "$P7_MOTION");; esac  # the phase-7 fine input
  data_of "$g"
  OMP_NUM_THREADS=1 "$PY" -m dgh_avatar.cli train fine --out "$P10/${g}_${v}.pt" --steps $((done_steps + P10_FINE_STEPS)) \
    --preset cpu --seed 0 --threads 1 --quiet --json "$P10/${g}_${v}.json" "${data[@]}" --coarse "$P10/${g}_coarse.pt" \
    "${CHAINS[@]}" "${motion[@]}" --lr 1e-4 --lr-final-ratio 0.1 --lr-decay-start "$done_steps" "$@"
}
p10_groom() {  # groom: its four runs in turn
  p10_coarse "$1" coarse && p10_coarse "$1" coarse_nosdf --no-sdf && p10_fine "$1" fine && p10_fine "$1" fine_noatt --no-attention
}
# one lane per groom (memory: the straight groom's data and decoder pool take ~10 GB, the ponytail's ~7 GB)
pids=()
for g in $P10_GROOMS; do p10_groom "$g" & pids+=($!); done
for p in "${pids[@]}"; do wait "$p"; done  # a failed lane stops the script (set -e) before the export
fi  # FROM_PHASE
"$PY" - "$P3" "$P4" "$P4_GROOMS" "$P5" "$P5_GROOMS" "$P6" "$P6_GROOMS" "$P7" "$P7_GROOMS" "$P8" "$P8_GROOMS" "$P9" "$P9_GROOMS" \
  "$P10" "$P10_GROOMS" <<'PYEOF'
import json, os, sys, time
from dgh_avatar.io_utils import write_json
from dgh_avatar.train.checkpoint import export_for_inference
p3, p4, p4_grooms, p5, p5_grooms = sys.argv[1], sys.argv[2], sys.argv[3].split(), sys.argv[4], sys.argv[5].split()
p6, p6_grooms = sys.argv[6], sys.argv[7].split()
p7, p7_grooms = sys.argv[8], sys.argv[9].split()
p8, p8_grooms = sys.argv[10], sys.argv[11].split()
p9, p9_grooms = sys.argv[12], sys.argv[13].split()
p10, p10_grooms = sys.argv[14], sys.argv[15].split()
path = "dgh_avatar/checkpoints/stage1_record.json"
rec = json.load(open(path))
spec = {"grooms": {}}


def report(key, path):  # a run's report into the record; a phase whose runs are gone keeps what was recorded then
    if os.path.exists(path):
        rec["grooms"][g][key] = json.load(open(path))
    elif key not in rec["grooms"][g]:
        raise SystemExit(f"{path}: missing, and the record has no {key!r}")


def record_phase(g, n, folder, note):  # the four run reports of phase n and what the phase did
    variants = ("coarse", "coarse_nosdf", "fine", "fine_noatt")
    ran_here = all(os.path.exists(f"{folder}/{g}_{v}.json") for v in variants)
    for v in variants:
        report(f"{v}_phase{n}", f"{folder}/{g}_{v}.json")
    if ran_here or f"phase{n}" not in rec["grooms"][g]:  # else: recorded when it ran
        rec["grooms"][g][f"phase{n}"] = {"date": time.strftime("%Y-%m-%d"), "work": folder,
                                         "note": f"{note} (scripts/ship_stage1.sh phase {n})"}


for g, work in (("straight", "runs/stage1_cpu"), ("ponytail", "runs/stage1_pony")):
    phase, final = ((6, p6) if g in p6_grooms else (5, p5) if g in p5_grooms else (4, p4) if g in p4_grooms
                    else (3, p3))
    fine_dir = p7 if g in p7_grooms else final
    if g in p8_grooms:
        record_phase(g, 8, p8, f"coarse and coarse_nosdf start new runs from their phase-{phase} weights in the "
                               "decoder stage (--feature-pool: frozen U-Nets, M on many cached frames per step); "
                               f"fine and fine_noatt continue their {fine_dir} runs on the new coarse model")
        final = fine_dir = p8
    if g in p9_grooms:
        c = (json.load(open(f"{p9}/{g}_coarse.json")) if os.path.exists(f"{p9}/{g}_coarse.json")
             else rec["grooms"][g]["coarse_phase9"])["config"]  # the schedule the runs had
        record_phase(g, 9, p9, f"all four models continue their {p8} runs: coarse and coarse_nosdf in the decoder "
                               f"stage (same pool; {c['lr']:g} constant to step {c['lr_decay_start']}, then decaying to "
                               f"{c['lr_final_ratio']:g}x at step {c['steps']}), fine and fine_noatt on the new coarse model")
        final = fine_dir = p9
    if g in p10_grooms:
        record_phase(g, 10, p10, "the runs of phases 1-9 are gone: all four models start from the phase-9 exports. "
                                 "coarse and coarse_nosdf: new decoder-stage runs (--init-from) with the head's motion "
                                 "as an extra input of M (--motion-history); fine: the fine export resumed on the new "
                                 "coarse model; fine_noatt: the fine export without its attention "
                                 "(checkpoint.without_attention), resumed the same way with --no-attention")
        final = fine_dir = p10
    export_for_inference(f"{final}/{g}_coarse.pt", f"dgh_avatar/checkpoints/stage1_{g}_coarse.pt", keep_canonical=True)
    export_for_inference(f"{fine_dir}/{g}_fine.pt", f"dgh_avatar/checkpoints/stage1_{g}_fine.pt", keep_canonical=False)
    if g in p7_grooms:
        for v in ("fine", "fine_noatt"):
            report(f"{v}_phase7", f"{p7}/{g}_{v}.json")
        rec["grooms"][g]["phase7"] = {"date": rec["grooms"][g].get("phase7", {}).get("date", time.strftime("%Y-%m-%d")), "work": p7,
                                      "note": f"fine and fine_noatt start new runs from their phase-{phase} weights "
                                              "with the head's motion as an extra D* input (--motion-history, "
                                              "zero-initialised) on the same coarse anchors (scripts/ship_stage1.sh phase 7)"}
    phases = [(3, p3)] + [(4, p4)] * (g in p4_grooms) + [(5, p5)] * (g in p5_grooms) + [(6, p6)] * (g in p6_grooms)
    for ph, folder in phases:
        for v in ("coarse", "coarse_nosdf", "fine", "fine_noatt"):
            report(f"{v}_phase{ph}", f"{folder}/{g}_{v}.json")
    rec["grooms"][g]["phase3"] = {"date": rec["grooms"][g].get("phase3", {}).get("date", time.strftime("%Y-%m-%d")), "work": p3,
                                  "note": "coarse and coarse_nosdf continue their phase-1 runs; fine and fine_noatt continue "
                                          "their phase-2 runs on the new coarse model (scripts/ship_stage1.sh phase 3)"}
    if phase == 6:
        rec["grooms"][g]["phase6"] = {"date": rec["grooms"][g].get("phase6", {}).get("date", time.strftime("%Y-%m-%d")), "work": p6,
                                      "note": "coarse and coarse_nosdf continue their phase-3 runs with the learning rate "
                                              "decaying to 0.1x over the new steps; fine and fine_noatt continue their "
                                              "phase-3 runs on the new coarse model (scripts/ship_stage1.sh phase 6)"}
    if g in p5_grooms:
        rec["grooms"][g]["phase5"] = {"date": rec["grooms"][g].get("phase5", {}).get("date", time.strftime("%Y-%m-%d")), "work": p5,
                                      "note": "all four models continue their phase-4 runs on the dataset plus "
                                              f"{work}/data_{g}_more (more training sequences of the same groom; "
                                              "coarse: the learning rate restarts at 1e-4 and decays to 0.1x; fine: on "
                                              "the new coarse model) (scripts/ship_stage1.sh phase 5)"}
    if g in p4_grooms:
        rec["grooms"][g]["phase4"] = {"date": rec["grooms"][g].get("phase4", {}).get("date", time.strftime("%Y-%m-%d")),
                                      "work": p4,
                                      "note": "coarse and coarse_nosdf continue their phase-3 runs with the learning rate "
                                              "decaying to 0.1x over the new steps; fine and fine_noatt continue their "
                                              "phase-3 runs on the new coarse model (scripts/ship_stage1.sh phase 4)"}
    rec["grooms"][g]["shipped"] = ("coarse_phase10 and fine_phase10" if g in p10_grooms else
                                   "coarse_phase9 and fine_phase9" if g in p9_grooms else
                                   "coarse_phase8 and fine_phase8" if g in p8_grooms else
                                   f"coarse_phase{phase} and fine_phase{7 if g in p7_grooms else phase}")
    spec["grooms"][g] = {"data": f"{work}/data_{g}", "split": "test", "coarse": f"{final}/{g}_coarse.pt",
                         "fine": f"{fine_dir}/{g}_fine.pt", "coarse_no_sdf": f"{final}/{g}_coarse_nosdf.pt",
                         "fine_no_attention": f"{fine_dir}/{g}_fine_noatt.pt"}
    if g in p5_grooms:  # the linear reference is fitted to all the training sequences the models saw
        spec["grooms"][g]["extra_data"] = [f"{work}/data_{g}_more"]
write_json(path, rec, indent=1)
print("exported the shipped coarse and fine models and updated", path)
write_json("results/deformation_spec.json", spec, indent=1)
PYEOF
OMP_NUM_THREADS=2 NUMBA_NUM_THREADS=2 "$PY" -m dgh_avatar.cli eval deformation --spec results/deformation_spec.json \
  --max-sequences "$EVAL_SEQUENCES" --max-frames "$EVAL_FRAMES" --out results --json results/deformation.json --seed 0 \
  --linear-baseline \
  --command-note "scripts/ship_stage1.sh (EVAL_SEQUENCES=$EVAL_SEQUENCES EVAL_FRAMES=$EVAL_FRAMES)"
