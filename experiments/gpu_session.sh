#!/usr/bin/env bash
# One device call of learning runs at the paper's sizes, side by side so that one's compiles overlap the other's
# GPU work (both are latency-bound at 100-1,700 worlds):
#   Table 1 (experiments.imitation: RIL, GCBC-relabel, GCBC; 17 goals x 100 rollouts), and IRIL-RPL on goal (a)
#   for RPL_ITERATIONS iterations (checkpoints and metrics.jsonl survive a timeout kill).
# Needs the play data at $RPL_DATA (carried), or GENERATE_MJX=1 to first generate 400 demos closed loop in KitchenEnv
# (make_play_data --physics mjx --verify-mjx: 122 s, and 87 s for its replay gate, on one H100 on 2026-12-13).
# Run on a GPU machine with the package installed. Writes logs and results to $WORK (default
# $OUT/work) and packs them into $OUT/learning.tgz (at most 8 files come back).
# Times measured here are under the other job's load: say so where they are quoted.
set -u
OUT=${OUT:-/tmp/out}; WORK=${WORK:-$OUT/work}; mkdir -p "$WORK"
DATA=${RPL_DATA:-.data/play_closed384.npz}
export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache} JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45  # two processes share the card
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$WORK/gpu.txt"
if [ -n "${GENERATE_MJX:-}" ]; then
  DATA=$WORK/play_mjx_closed.npz
  timeout ${GENERATE_SECONDS:-300} python -m experiments.make_play_data --physics mjx --num ${NUM_DEMOS:-400} \
    --seed 0 --verify-mjx --out "$DATA" 2>&1 | grep -v -i warp | tail -60 > "$WORK/generate.log"
fi
( timeout ${IMITATION_SECONDS:-540} python -m experiments.imitation --data.dataset "$DATA" --no-progress \
  --steps ${IMITATION_STEPS:-20000} --run-dir /tmp/runs/imitation --out-dir "$WORK" 2>&1 | grep -v -i warp \
  | tail -60 > "$WORK/imitation.log" ) &
( timeout ${RPL_SECONDS:-540} python -m experiments.rpl --preset paper --variant "${RPL_VARIANT:-iril}" \
  --data.dataset "$DATA" --iterations ${RPL_ITERATIONS:-20} --no-video --no-progress ${RPL_EXTRA:-} \
  --run-dir /tmp/runs/rpl 2>&1 | grep -v -i warp | tail -80 > "$WORK/rpl.log" ) &
wait
cp /tmp/runs/rpl/metrics.jsonl "$WORK/rpl_metrics.jsonl" 2>/dev/null
cp /tmp/runs/rpl/summary.json "$WORK/rpl_summary.json" 2>/dev/null
cp /tmp/runs/rpl/*.png "$WORK/" 2>/dev/null
for m in /tmp/runs/imitation/*/metrics.jsonl; do cp "$m" "$WORK/imitation_$(basename "$(dirname "$m")")_metrics.jsonl"; done 2>/dev/null
tar czf "$OUT/learning.tgz" -C "$WORK" . && cp "$WORK"/*.log "$WORK"/*.md "$OUT"/ 2>/dev/null
tail -25 "$WORK/imitation.log"; tail -25 "$WORK/rpl.log"
