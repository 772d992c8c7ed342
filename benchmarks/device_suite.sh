#!/usr/bin/env bash
# One device call for the environment: C MuJoCo reference, then every MJX (variant, batch) program compiled by
# parallel workers while the scripted play data is gated in MJX, then the timings one by one.
#   bash benchmarks/device_suite.sh    (on a GPU machine with the package installed; PLAY names the play data)
# Writes $OUT/env_throughput.json, $OUT/env.log, $OUT/gate.log and the MJX-gated play data $OUT/play_mjx.npz.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PLAY=${PLAY:-.data/play400_v3_actions.npz}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
gate="python -m experiments.make_play_data --from-data $PLAY --verify-mjx --out $OUT/play_mjx.npz 2>&1 | grep -v -i warp > $OUT/gate.log"
timeout ${ENV_TIMEOUT:-540} python -m benchmarks.env_throughput --jobs ${JOBS:-14} --beside-compile "$gate" \
  --out "$OUT/env_throughput.json" 2>&1 | grep -v -i warp > "$OUT/env.log"
tail -30 "$OUT/env.log"; tail -5 "$OUT/gate.log"
