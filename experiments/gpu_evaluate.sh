#!/usr/bin/env bash
# One device call of experiments.evaluate: the policies in .data/policies/* (checkpoints carried from another
# machine, e.g. fine-tuned with --physics c on a CPU) and nearest neighbour on EVAL_GOAL, in MJX on the card, at
# the start-noise levels EVAL_NOISE, EVAL_SEEDS x 100 worlds each; then, with EVAL_C_ITERATIONS > 0, that many
# paper-size RRF iterations with --physics c (C MuJoCo rollouts on this machine's cores, the update on the card)
# from the first policy, for the per-iteration time. Run on a GPU machine with the package installed
# (carry .whl, .assets, the data file and .data/policies). Comes back in $OUT: one JSON per evaluation, the logs.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
DATA=${RPL_DATA:-.data/play_closed384.npz}
GOAL=${EVAL_GOAL:-microwave,kettle,light,slider}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
ev() {  # name, then experiments.evaluate's arguments
  local name=$1; shift
  timeout "${EVAL_SECONDS:-240}" python -m experiments.evaluate "$@" --physics mjx --seeds "${EVAL_SEEDS:-2}" \
    --reset-noise ${EVAL_NOISE:-0 0.1} --out "$OUT/eval_$name.json" 2>&1 | grep -v -i warp | tail -5 | tee "$OUT/eval_$name.log"
}
first=""
for p in .data/policies/*/; do
  name=$(basename "$p"); [ -z "$first" ] && first=$p
  ev "$name" "$p"
done
ev nearest nearest --goal "$GOAL" --dataset "$DATA"
if [ "${EVAL_C_ITERATIONS:-0}" -gt 0 ] && [ -n "$first" ]; then
  timeout "${EVAL_C_SECONDS:-200}" python -m experiments.rpl --preset paper --physics c --variant iril \
    --low-reward-timing segment_end --ril-checkpoint "$first" --data.dataset "$DATA" \
    --iterations "$EVAL_C_ITERATIONS" --iters-per-chunk 1 --checkpoint-every "$EVAL_C_ITERATIONS" --eval-every 0 \
    --no-evaluate --no-video --no-progress --run-dir /tmp/runs/c_physics 2>&1 | grep -v -i warp | tail -5 > "$OUT/c_physics.log"
  cp /tmp/runs/c_physics/metrics.jsonl "$OUT/c_physics_metrics.jsonl" 2>/dev/null
  nproc > "$OUT/nproc.txt"
fi
