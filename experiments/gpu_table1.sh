#!/usr/bin/env bash
# One device call: play data in KitchenEnv, then Table 1 (experiments.imitation: RIL, GCBC-relabel, GCBC; 17 goals
# x 100 rollouts). Run on a GPU machine with the package installed.
#   GATE_FROM=PATH     C-made play data (carried): replayed open loop in KitchenEnv first; the kept demos, with the
#                      states KitchenEnv observed, go to $OUT/play_gated.npz and are what Table 1 trains on.
#   GENERATE_MJX=1     beside it, 400 demos generated closed loop in KitchenEnv (scripted_mjx) -> $OUT/play_closed.npz.
#   RPL_DATA=PATH      without GATE_FROM: the play data Table 1 trains on.
# table1.md/json are rewritten after every method, so a timeout keeps the finished ones; at most 8 files come back.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache} JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
DATA=${RPL_DATA:-.data/play_closed384.npz}
if [ -n "${GENERATE_MJX:-}" ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.3  # up to three processes share the card
  ( timeout ${GENERATE_SECONDS:-300} python -m experiments.make_play_data --physics mjx --num ${NUM_DEMOS:-400} \
    --seed 0 --verify-mjx --out "$OUT/play_closed.npz" 2>&1 | grep -v -i warp > "$OUT/generate.log" ) &
fi
if [ -n "${GATE_FROM:-}" ]; then
  timeout ${GATE_SECONDS:-240} python -m experiments.make_play_data --from-data "$GATE_FROM" --verify-mjx \
    --out "$OUT/play_gated.npz" 2>&1 | grep -v -i warp > "$OUT/gate.log"
  tail -3 "$OUT/gate.log"
  DATA=$OUT/play_gated.npz
fi
{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  timeout ${IMITATION_SECONDS:-420} python -m experiments.imitation --data.dataset "$DATA" --no-progress \
    --steps ${IMITATION_STEPS:-20000} --run-dir /tmp/runs/imitation --out-dir "$OUT" 2>&1 | grep -v -i warp
} > "$OUT/imitation.log"
wait
tar czf "$OUT/metrics.tgz" -C /tmp/runs/imitation . 2>/dev/null
tail -30 "$OUT/imitation.log"; cat "$OUT/table1.md" 2>/dev/null; tail -4 "$OUT/generate.log" 2>/dev/null
