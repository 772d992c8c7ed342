#!/usr/bin/env bash
# The whole device budget in one call: env throughput, RIL steps/s and the 17-goal iteration, then the learning
# runs of experiments/gpu_session.sh (Table 1, IRIL-RPL on goal (a)) with what time is left.
# Returns $OUT/bench.log, $OUT/bench.tgz (JSON), $OUT/learning.tgz and the learning logs.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT/bench"
export RPL_CACHE=/tmp/rpl_cache JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
{
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout ${ENV_SECONDS:-110} python -m benchmarks.env_throughput --batches 100,1700 \
  --variants "default_0.008x10_newton4/8" --no-check --c-steps 280 --out "$OUT/bench/env_throughput.json"
timeout ${TRAIN_SECONDS:-110} python -m benchmarks.train_throughput --skip eval,rrf \
  --out "$OUT/bench/train_throughput.json"
} 2>&1 | grep -v -i warp > "$OUT/bench.log"
tar czf "$OUT/bench.tgz" -C "$OUT" bench && rm -rf "$OUT/bench"
IMITATION_SECONDS=${IMITATION_SECONDS:-170} RPL_SECONDS=${RPL_SECONDS:-160} RPL_EXTRA=${RPL_EXTRA:---eval-every 0} bash experiments/gpu_session.sh
