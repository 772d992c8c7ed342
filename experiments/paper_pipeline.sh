#!/usr/bin/env bash
# The paper's main pipeline in pieces of at most $BUDGET seconds, on a machine where the package is installed (a GPU:
# MJX's Warp engine; docs/paper_at_scale.md has the costs): `experiments.rpl_all --preset paper` trains RIL on 400
# scripted play demos, fine-tunes the 17 goals at once for $ITERATIONS iterations and distils them into one policy.
#
#   BUDGET=540 bash experiments/paper_pipeline.sh     # again and again until "pipeline done"
#
# SCENE=stock (the default) trains on gymnasium-robotics' FrankaKitchen-v1 scene itself, unedited, at its own step,
# 0.002 s x 40 substeps, with NEWTON 8/16, on play made on that scene (C MuJoCo, FrankaKitchen-v1's own physics);
# SCENE=edited trains on the package's edited model (faster on MJX's JAX engine, but its policies do not transfer to
# FrankaKitchen-v1: BENCHMARKS.md, "Trained policies in FrankaKitchen-v1 itself"). The run goes to $RUN
# (runs/paper_dapg_<scene>_<step>; runs/paper_dapg_<scene> at 0.008 s), the play data to $DATA.
# STEP=0.004 or STEP=0.008 trains the stock scene at a coarser step (the same 0.08 s control period), 2x / 4.3x
# cheaper per iteration (27.4 s at 0.002 s on one H200, 6.3 s at 0.008 s), but 0.008 s lets some policies learn
# grasps that FrankaKitchen-v1 does not reproduce, and 0.004 s loses most of the same (results/rpl_all_stock_17goals,
# "Where the transfer is lost"); the first stock pipeline ran at 0.008 s.
#
# Each invocation makes the play data if $DATA is missing (C MuJoCo on every core), then starts the run or goes on
# from its newest checkpoint (--resume). The driver gets --stop-after-seconds (the budget left less $MARGIN = 40 s
# for its imports and exit): it stops at the last chunk's end that fits, checkpointed, and records its piece. Should
# it overrun, SIGTERM ends it at the budget (SIGKILL 60 s later, should it be in a call that does not return to
# Python, e.g. a chunk of Warp steps or Warp's kernel build): it keeps its newest checkpoint (rpl_all: every
# $CHECKPOINT_EVERY = 5 iterations, ~2 minutes of the 17 goals at 0.002 s; compare: at its evaluations, every 10)
# and exits 143 (137 when killed; its pieces.jsonl row then counts to its last checkpoint). rpl_all's distillation and
# evaluations after the last iteration are one stage that cannot stop midway: a piece whose fine-tuning ends with
# less than $FINAL_STAGE = 360 s of its limit left stops there, checkpointed, and the next piece does only them
# (--final-stage-seconds; 1-2 minutes measured at 0.008 s, an estimated 3-4 at 0.002 s). Both drivers run one
# iteration per jitted chunk ($ITERS_PER_CHUNK = 1: the same keys as any other cut; compare still evaluates every
# 10), so a piece stops within an iteration (~25 s at 0.002 s) of its budget. Copy $RUN along to go on elsewhere: keep the same
# relative $DATA path (the run's settings name it) and carry $DATA itself: made again from its seed on another
# processor the stock set can differ (BENCHMARKS.md, "Play data"), and a resume refuses other play data.
# SETTINGS=tuned (the default) fine-tunes with the three departures from the paper measured to help at its size on goal
# (a) (results/README.md): the low level's subgoal reward paid at segment ends, its log-std starting at mjrl's floor
# (-3) and the high level proposing its mean in the training rollouts; SETTINGS=paper runs the Appendix's settings.
# PRESET=tiny ITERATIONS=2 NUM_DEMOS=23 runs the same steps at the tests' size (a smoke run on a CPU, ~3-9 minutes).
#
# JOB=compare runs Fig. 5 the same way: `experiments.compare --preset paper` on the 17 goals for $METHODS (the
# names of experiments.compare_methods.METHODS) and $SEEDS (batched into one program per method), its report
# $RUN/compare_$TAG.json, resumed piece after piece until it holds every method ("compare done"):
#   JOB=compare STEP=0.008 TAG=fig5_rpl METHODS="rpl_iril rpl_dapg rpl_npg" SEEDS="0 1 2" SETTINGS=paper BUDGET=540 \
#     bash experiments/paper_pipeline.sh
set -u -o pipefail
SCENE=${SCENE:-stock}
STEP=${STEP:-0.002}
case "$STEP" in
  0.008|0.004|0.002) ;;
  *) echo "STEP must be one of 0.008, 0.004, 0.002; got '$STEP'" >&2; exit 2 ;;
esac
case "$SCENE" in
  stock) PHYSICS_FLAGS="--env.model.scene stock --env.model.timestep $STEP --env.model.iterations 8 --env.model.ls_iterations 16" ;;
  edited) PHYSICS_FLAGS="" ;;
  *) echo "SCENE must be one of stock, edited; got '$SCENE'" >&2; exit 2 ;;
esac
SETTINGS=${SETTINGS:-tuned}
case "$SETTINGS" in
  tuned) SETTING_FLAGS="--low-reward-timing segment_end --finetune-log-std -3 --high-rollout mean" ;;
  paper) SETTING_FLAGS="" ;;
  *) echo "SETTINGS must be one of tuned, paper; got '$SETTINGS'" >&2; exit 2 ;;
esac
JOB=${JOB:-rpl_all}
STEP_TAG=""; if [ "$SCENE" = stock ] && [ "$STEP" != 0.008 ]; then STEP_TAG="_$STEP"; fi
case "$JOB" in
  rpl_all) RUN=${RUN:-runs/paper_dapg_$SCENE$STEP_TAG} ;;
  compare) RUN=${RUN:-runs/fig5_$SCENE$STEP_TAG}; TAG=${TAG:-fig5}; METHODS=${METHODS:-rpl_dapg gcbc_npg}; SEEDS=${SEEDS:-0 1} ;;
  *) echo "JOB must be one of rpl_all, compare; got '$JOB'" >&2; exit 2 ;;
esac
DATA=${DATA:-runs/play400_$SCENE.npz}
BUDGET=${BUDGET:-540}
PRESET=${PRESET:-paper}
VARIANT=${VARIANT:-dapg}
ITERATIONS=${ITERATIONS:-300}
OUT_DIR=${OUT_DIR:-$RUN/report}
NUM_DEMOS=${NUM_DEMOS:-400}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-5}
ITERS_PER_CHUNK=${ITERS_PER_CHUNK:-1}
MARGIN=${MARGIN:-40}
FINAL_STAGE=${FINAL_STAGE:-360}
start=$(date +%s)

if [ "$JOB" = rpl_all ] && [ -f "$RUN/all_goals.json" ]; then
  echo "pipeline done: $RUN/all_goals.md"; exit 0
fi
report="$RUN/compare_${TAG:-}.json"
compare_done() {  # the report holds every one of $METHODS
  [ -f "$report" ] && python - "$report" $METHODS <<'PY'
import json, sys
saved = json.load(open(sys.argv[1])).get("methods", {})
sys.exit(0 if all(m in saved for m in sys.argv[2:]) else 1)
PY
}
if [ "$JOB" = compare ] && compare_done; then
  echo "compare done: $report"; exit 0
fi
if [ ! -f "$DATA" ]; then
  mkdir -p "$(dirname "$DATA")"
  python -m experiments.make_play_data --num "$NUM_DEMOS" --seed 0 --scene "$SCENE" --workers 0 --out "$DATA" \
    | tail -1 || exit
fi
resume=()
left=$(( BUDGET - ($(date +%s) - start) ))
[ "$left" -gt $(( MARGIN + 30 )) ] || { echo "no time left in the budget after the play data; run again"; exit 124; }
limit=(--stop-after-seconds $(( left - MARGIN )))
if [ "$JOB" = rpl_all ]; then
  if [ -n "$(ls -A "$RUN/checkpoints" 2>/dev/null)" ]; then resume=(--resume); fi
  # shellcheck disable=SC2086
  timeout --signal=TERM --kill-after=60 "$left" python -m experiments.rpl_all --preset "$PRESET" --variant "$VARIANT" \
    --iterations "$ITERATIONS" --data.dataset "$DATA" --run-dir "$RUN" --out-dir "$OUT_DIR" --no-progress \
    --checkpoint-every "$CHECKPOINT_EVERY" --iters-per-chunk "$ITERS_PER_CHUNK" "${limit[@]}" \
    --final-stage-seconds "$FINAL_STAGE" $PHYSICS_FLAGS $SETTING_FLAGS ${EXTRA:-} "${resume[@]}"
else
  if [ -f "$report" ] || [ -n "$(ls -A "$RUN/compare_$TAG.checkpoints" 2>/dev/null)" ]; then resume=(--resume); fi
  # shellcheck disable=SC2086
  timeout --signal=TERM --kill-after=60 "$left" python -m experiments.compare --preset "$PRESET" --tag "$TAG" --methods $METHODS \
    --seeds $SEEDS --iterations "$ITERATIONS" --data.dataset "$DATA" --out-dir "$RUN" --no-progress "${limit[@]}" \
    --iters-per-chunk "$ITERS_PER_CHUNK" \
    $PHYSICS_FLAGS $SETTING_FLAGS ${EXTRA:-} "${resume[@]}"
fi
rc=$?
if [ "$rc" -eq 0 ] && [ "$JOB" = rpl_all ] && [ -f "$RUN/all_goals.json" ]; then
  echo "pipeline done: $RUN/all_goals.md"
elif [ "$rc" -eq 0 ] && [ "$JOB" = compare ] && compare_done; then
  echo "compare done: $report"
elif [ "$rc" -eq 0 ]; then
  echo "piece ended before its budget ($BUDGET s), at a checkpoint; run the same command again to go on"
elif [ "$rc" -eq 143 ] || [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
  echo "piece ended at the budget ($BUDGET s); run the same command again to go on"
fi
exit "$rc"
