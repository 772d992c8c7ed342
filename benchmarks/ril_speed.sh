#!/usr/bin/env bash
# RIL gradient steps/s on the device (benchmarks.train_throughput's RIL row: both samplers' searchsorted methods),
# once with XLA's defaults and once with the while loop captured as a CUDA-graph command buffer, so that the scan's
# per-step kernel launches are replayed from a graph. Run on a GPU machine with the package installed.
# Writes $OUT/ril_speed.json and $OUT/ril_speed_cmdbuf.json; ~1 minute.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
timeout 90 python -m benchmarks.train_throughput --skip eval,rrf,multigoal,c --out "$OUT/ril_speed.json" 2>&1 \
  | grep -v -i warp | tail -2
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL \
--xla_gpu_graph_min_graph_size=1" timeout 90 python -m benchmarks.train_throughput --skip eval,rrf,multigoal,c \
  --out "$OUT/ril_speed_cmdbuf.json" 2>&1 | grep -v -i warp | tail -2
