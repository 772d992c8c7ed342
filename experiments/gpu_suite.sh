#!/usr/bin/env bash
# The learning runs at the paper's sizes on one GPU machine where the package is installed, in MJX on the card:
#   OUT=/tmp/out bash experiments/gpu_suite.sh table1     # Table 1 (experiments.imitation), optionally the play data first
#   OUT=/tmp/out bash experiments/gpu_suite.sh rpl        # RPL fine-tuning on one goal, variants side by side
#   OUT=/tmp/out bash experiments/gpu_suite.sh compare    # experiments.compare (Fig. 5's methods), merged into one table
#   OUT=/tmp/out bash experiments/gpu_suite.sh evaluate   # saved policies and nearest neighbour in MJX, start noise
# Each part writes its results and logs under $OUT and the run directories under $RUNS (default $OUT/runs), and
# fits one 10-minute run: every timeout is cut to what is left of $BUDGET seconds (default 570) since the part
# started. The play data is $RPL_DATA (default .data/play_closed384.npz); the flags of each part are below.
#
# Side by side (the default for rpl and compare) one card serves the jobs at once, each with a share of its memory
# (MEM_FRACTION); SERIAL=1 runs them one after the other: on one H200 (2026-12-13) two processes took 18.3 s per RPL
# iteration each against 7.5 s for one alone, but each serial job pays its own compile (~1.5 min).
#
# table1: play data in KitchenEnv, then Table 1 (RIL, GCBC-relabel, GCBC; 17 goals x 100 rollouts, IMITATION_STEPS
#   Adam steps). table1.md/json are rewritten after every method, so a timeout keeps the finished ones; RESUME=1
#   keeps the methods trained in $RUNS/imitation by an interrupted run of the same settings.
#     GATE_FROM=PATH   C-made play data: replayed open loop in KitchenEnv first; the kept demos, with the states
#                      KitchenEnv observed, go to $OUT/play_gated.npz and are what Table 1 trains on.
#     GENERATE_MJX=1   beside it, NUM_DEMOS (400) demos generated closed loop in KitchenEnv (scripted_mjx,
#                      make_play_data --physics mjx --verify-mjx) -> $OUT/play_closed.npz.
#     RPL_DATA=PATH    without GATE_FROM: the play data Table 1 trains on.
# rpl: experiments.rpl --preset paper on one goal for RPL_ITERATIONS (500) iterations, one process per variant:
#     RPL_VARIANTS="iril npg dapg" RPL_SECONDS=480 bash experiments/gpu_suite.sh rpl
#   An entry LABEL=VARIANT runs VARIANT under the name LABEL with the flags of RPL_EXTRA_LABEL added to RPL_EXTRA's:
#     RPL_VARIANTS="lowstd=iril npg" RPL_EXTRA="--eval-every 5" RPL_EXTRA_lowstd="--finetune-log-std -3" SERIAL=1 ...
#   A run killed by its timeout keeps its metrics.jsonl and checkpoints (every 10 iterations) in $RUNS/rpl_LABEL,
#   and the same command goes on from there (--resume). Writes LABEL_metrics.jsonl, LABEL_config.json, rpl_LABEL.log.
# compare: experiments.compare --preset paper (100 rollouts x 280 steps per goal and iteration) on CMP_GOALS (goal (a)
#   and two more, '|'-separated), seeds CMP_SEEDS (0 1), CMP_ITERATIONS (4) iterations, evaluated every
#   CMP_EVAL_EVERY (2) on CMP_EVAL_ROLLOUTS (40) worlds per goal, one process per method of CMP_METHODS, each
#   writing $WORK/compare_<method>.json (WORK: default $OUT/compare_parts), then --merge into one table and figure,
#   $OUT/compare_<CMP_TAG>.{md,png,json} (CMP_TAG: gpu). SERIAL=1: every method in one process within CMP_SECONDS
#   (one JAX start, methods of the same initialisation share its training, and the report is written after every
#   method, so a timeout keeps the methods done). CMP_EXTRA adds flags to every run (e.g. "--finetune-log-std -3");
#   RESUME=1 continues the stopped runs of the same settings (compare --resume).
#     CMP_METHODS="rpl_iril gcbc_npg dapg_gcbc hiro nearest" CMP_ITERATIONS=4 CMP_EVAL_EVERY=2 \
#       bash experiments/gpu_suite.sh compare
# evaluate: experiments.evaluate --physics mjx on the policies in EVAL_POLICIES/* (default .data/policies, e.g.
#   checkpoints fine-tuned with --physics c on a CPU) and nearest neighbour on EVAL_GOAL, at the start-noise levels
#   EVAL_NOISE (0 0.1), EVAL_SEEDS (2) x 100 worlds each; then, with EVAL_C_ITERATIONS > 0, that many paper-size
#   IRIL-RPL iterations with --physics c (C MuJoCo rollouts on this machine's cores, the update on the card) from
#   the first policy (in name order), for the per-iteration time. Writes eval_<name>.json and .log, and c_physics.log,
#   c_physics_metrics.jsonl and nproc.txt (the run directory $RUNS/c_physics is made afresh each time).
set -u -o pipefail
OUT=${OUT:-/tmp/out}; RUNS=${RUNS:-$OUT/runs}; mkdir -p "$OUT" "$RUNS"
DATA=${RPL_DATA:-.data/play_closed384.npz}
BUDGET=${BUDGET:-570}
export PYTHONUNBUFFERED=1
start=$(date +%s)
if command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$OUT/gpu.txt"
fi
quiet() { grep -v -i warp; }  # Warp's kernel-cache lines
cap() {  # SECONDS: the smaller of SECONDS and what is left of the budget (at least 1)
  local left=$(( BUDGET - ($(date +%s) - start) ))
  [ "$left" -lt "$1" ] || left=$1
  [ "$left" -gt 0 ] || left=1
  echo "$left"
}
side_by_side() {  # JOBS SECONDS MEM_FRACTION: sets `seconds`, each job's time limit, and the card's share per job
  seconds=$2
  if [ -n "${SERIAL:-}" ]; then
    seconds=$(( $2 / $1 ))
  else
    export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-$3}
  fi
}
launch() {  # CMD...: in the background, or in the foreground with SERIAL=1
  if [ -z "${SERIAL:-}" ]; then "$@" & else "$@"; fi
}
resume=()
[ -n "${RESUME:-}" ] && resume=(--resume)

case "${1:-}" in
  table1)
    if [ -n "${GENERATE_MJX:-}" ]; then
      export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.3}  # up to three processes share the card
      ( timeout "$(cap ${GENERATE_SECONDS:-300})" python -m experiments.make_play_data --physics mjx \
        --num ${NUM_DEMOS:-400} --seed 0 --verify-mjx --out "$OUT/play_closed.npz" 2>&1 | quiet > "$OUT/generate.log" ) &
    fi
    if [ -n "${GATE_FROM:-}" ]; then
      timeout "$(cap ${GATE_SECONDS:-240})" python -m experiments.make_play_data --from-data "$GATE_FROM" --verify-mjx \
        --out "$OUT/play_gated.npz" 2>&1 | quiet > "$OUT/gate.log"
      tail -3 "$OUT/gate.log"
      DATA=$OUT/play_gated.npz
    fi
    timeout "$(cap ${IMITATION_SECONDS:-420})" python -m experiments.imitation --data.dataset "$DATA" --no-progress \
      --steps ${IMITATION_STEPS:-20000} --run-dir "$RUNS/imitation" --out-dir "$OUT" "${resume[@]}" 2>&1 | quiet \
      > "$OUT/imitation.log"
    rc=$?
    wait
    tail -30 "$OUT/imitation.log"; cat "$OUT/table1.md" 2>/dev/null; tail -4 "$OUT/generate.log" 2>/dev/null
    exit "$rc" ;;

  rpl)
    VARIANTS=${RPL_VARIANTS:-iril npg dapg}
    side_by_side "$(echo $VARIANTS | wc -w)" "$(cap ${RPL_SECONDS:-480})" 0.3
    labels=""
    for entry in $VARIANTS; do
      v=${entry##*=}; label=${entry%%=*}; extra_var="RPL_EXTRA_$label"; extra="${RPL_EXTRA:-} ${!extra_var:-}"
      labels="$labels $label"
      run_dir=$RUNS/rpl_$label; go_on=()
      [ -n "$(ls -A "$run_dir/checkpoints" 2>/dev/null)" ] && go_on=(--resume)  # a run stopped earlier: continue it
      run_rpl() {
        # shellcheck disable=SC2086
        timeout "$(cap $seconds)" python -m experiments.rpl --preset paper --variant "$v" --data.dataset "$DATA" \
          --iterations ${RPL_ITERATIONS:-500} --no-video --no-progress "${go_on[@]}" $extra --run-dir "$run_dir" \
          2>&1 | quiet | tail -60 > "$OUT/rpl_$label.log"
      }
      launch run_rpl
    done
    wait
    for label in $labels; do
      cp "$RUNS/rpl_$label/metrics.jsonl" "$OUT/${label}_metrics.jsonl" 2>/dev/null
      cp "$RUNS/rpl_$label/config.json" "$OUT/${label}_config.json" 2>/dev/null
    done
    for label in $labels; do echo "== $label"; tail -8 "$OUT/rpl_$label.log"; done ;;

  compare)
    METHODS=${CMP_METHODS:-rpl_iril gcbc_npg dapg_gcbc hiro nearest}
    GOALS=${CMP_GOALS:-"microwave,kettle,light switch,slide cabinet|microwave,kettle,bottom burner,slide cabinet|kettle,top burner,light switch,slide cabinet"}
    IFS='|' read -r -a goals <<< "$GOALS"
    WORK=${WORK:-$OUT/compare_parts}; mkdir -p "$WORK"
    side_by_side "$(echo $METHODS | wc -w)" "$(cap ${CMP_SECONDS:-470})" 0.15
    groups=$METHODS
    if [ -n "${SERIAL:-}" ]; then groups=all; seconds=$(cap ${CMP_SECONDS:-470}); fi
    for m in $groups; do
      methods=$m
      [ "$m" = all ] && methods=$METHODS
      run_compare() {
        # shellcheck disable=SC2086
        timeout "$(cap $seconds)" python -m experiments.compare --preset paper --methods $methods --goals "${goals[@]}" \
          --seeds ${CMP_SEEDS:-0 1} --iterations ${CMP_ITERATIONS:-4} --eval-every ${CMP_EVAL_EVERY:-2} \
          --eval-rollouts ${CMP_EVAL_ROLLOUTS:-40} --data.dataset "$DATA" --no-progress ${CMP_EXTRA:-} --tag "$m" \
          --out-dir "$WORK" "${resume[@]}" 2>&1 | quiet | tail -40 > "$WORK/compare_$m.log"
      }
      launch run_compare
    done
    wait
    parts=()
    for m in $groups; do [ -f "$WORK/compare_$m.json" ] && parts+=("$WORK/compare_$m.json"); done
    [ ${#parts[@]} -gt 0 ] && python -m experiments.compare --merge "${parts[@]}" --tag "${CMP_TAG:-gpu}" \
      --out-dir "$OUT" 2>&1 | quiet | tail -30
    for m in $groups; do echo "== $m"; tail -12 "$WORK/compare_$m.log"; done ;;

  evaluate)
    # one persistent compilation cache for the evaluations (the drivers' own: <data.cache_dir>/jax)
    export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-${RPL_CACHE:-$HOME/.cache/rpl_jax}/jax}
    GOAL=${EVAL_GOAL:-microwave,kettle,light,slider}
    ev() {  # name, then experiments.evaluate's arguments
      local name=$1; shift
      # shellcheck disable=SC2086
      timeout "$(cap ${EVAL_SECONDS:-240})" python -m experiments.evaluate "$@" --physics mjx --seeds "${EVAL_SEEDS:-2}" \
        --reset-noise ${EVAL_NOISE:-0 0.1} --out "$OUT/eval_$name.json" 2>&1 | quiet | tail -5 | tee "$OUT/eval_$name.log"
    }
    first=""
    for p in "${EVAL_POLICIES:-.data/policies}"/*/; do
      [ -d "$p" ] || continue
      name=$(basename "$p"); [ -z "$first" ] && first=$p
      ev "$name" "$p"
    done
    ev nearest nearest --goal "$GOAL" --dataset "$DATA"
    if [ "${EVAL_C_ITERATIONS:-0}" -gt 0 ] && [ -n "$first" ]; then
      rm -rf "$RUNS/c_physics"
      timeout "$(cap ${EVAL_C_SECONDS:-200})" python -m experiments.rpl --preset paper --physics c --variant iril \
        --low-reward-timing segment_end --ril-checkpoint "$first" --data.dataset "$DATA" \
        --iterations "$EVAL_C_ITERATIONS" --iters-per-chunk 1 --checkpoint-every "$EVAL_C_ITERATIONS" --eval-every 0 \
        --no-evaluate --no-video --no-progress --run-dir "$RUNS/c_physics" 2>&1 | quiet | tail -5 > "$OUT/c_physics.log"
      cp "$RUNS/c_physics/metrics.jsonl" "$OUT/c_physics_metrics.jsonl" 2>/dev/null
      nproc > "$OUT/nproc.txt"
    fi ;;

  *) echo "usage: gpu_suite.sh table1|rpl|compare|evaluate" >&2; exit 2 ;;
esac
