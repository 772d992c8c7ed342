#!/usr/bin/env bash
# One device call: env throughput + training throughput, logs and JSON under $OUT.
#   bash benchmarks/device_suite.sh            (after the device header of ../shared/device/prepare.sh)
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
timeout ${ENV_TIMEOUT:-260} python -m benchmarks.env_throughput --batches 100,1700,8192 --variant-batches 1700 \
  --variants "default_0.008x10_newton4/8,0.008x10_newton3/6" --out "$OUT/env_throughput.json" 2>&1 \
  | grep -v -i warp | tee "$OUT/env_throughput.log"
timeout ${TRAIN_TIMEOUT:-300} python -m benchmarks.train_throughput --variants npg,iril \
  --out "$OUT/train_throughput.json" 2>&1 | grep -v -i warp | tee "$OUT/train_throughput.log"
