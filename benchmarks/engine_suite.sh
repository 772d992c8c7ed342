#!/usr/bin/env bash
# The engines side by side on one GPU machine where the package is installed (the `warp` extra included):
#   OUT=results/engines bash benchmarks/engine_suite.sh env      # env throughput: C MuJoCo, Warp, JAX engine
#   OUT=results/engines bash benchmarks/engine_suite.sh train    # training throughput on Warp
#   OUT=results/engines bash benchmarks/engine_suite.sh stock    # the stock FrankaKitchen-v1 scene on Warp
#   OUT=results/engines bash benchmarks/engine_suite.sh core     # one call: DAPG training sizes on Warp, then
#                                                                # env steps/s on Warp and the JAX engine at 100
#   OUT=results/engines bash benchmarks/engine_suite.sh graph    # Warp's CUDA-graph modes and fewer substeps
#   OUT=results/engines bash benchmarks/engine_suite.sh stock_knobs  # the stock pipeline's physics: graph modes,
#                                                                # buffer sizes, solver iterations
#   OUT=results/engines PLAY=runs/play400_stock.npz bash benchmarks/engine_suite.sh profile  # the stock step by stage
# Each part writes its JSON and log under $OUT and fits one 10-minute call (the first Warp call also builds
# MuJoCo Warp's kernels: ~1 min for the edited model, ~5 min for the stock scene; cached in ~/.cache/warp).
set -u -o pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$OUT/gpu.txt"
quiet() { grep -v -E '^Module |^Warp |^   ' ; }  # Warp's kernel-cache lines
D=default_0.008x10_newton4/8_condim3
case "${1:-env}" in
  env)
    timeout ${T_WARP:-300} python -m benchmarks.env_throughput --engines warp --variants ${VARIANTS:-$D} \
      --batches 1,100,1700,8192,32768 --variant-batches 1700 --steps 280 --variant-steps 56 --big-steps 56 --check \
      --out "$OUT/env_warp.json" 2>&1 | quiet | tee "$OUT/env_warp.log"
    timeout ${T_JAX:-200} python -m benchmarks.env_throughput --engines jax --no-c --variants $D --batches ${JAX_BATCHES:-100,1700} \
      --steps 28 --big-steps 28 --jobs 2 --out "$OUT/env_jax.json" 2>&1 | quiet | tee "$OUT/env_jax.log" ;;
  train)
    timeout ${T_TRAIN:-560} python -m benchmarks.train_throughput --engine warp --variants npg,dapg --skip ril \
      --out "$OUT/train_warp.json" 2>&1 | quiet | tee "$OUT/train_warp.log" ;;
  stock)
    timeout ${T_STOCK:-560} python -m benchmarks.env_throughput --engines warp --c-steps 56 \
      --variants ${STOCK_VARIANTS:-stock_0.004x20_newton8/16,stock_0.008x10_newton8/16} --variant-batches 100,1700,8192 \
      --variant-steps 28 --check --check-variants ${STOCK_CHECK:-stock_0.004x20_newton8/16,stock_0.008x10_newton8/16} \
      --out "$OUT/env_stock.json" 2>&1 | quiet | tee "$OUT/env_stock.log" ;;
  core)
    timeout ${T_TRAIN:-300} python -m benchmarks.train_throughput --engine warp --variants dapg --skip ril \
      --out "$OUT/train_warp.json" 2>&1 | quiet | tee "$OUT/train_warp.log"
    timeout ${T_WARP:-150} python -m benchmarks.env_throughput --engines warp --variants $D \
      --batches 100,1700,8192 --variant-batches 1700 --steps 280 --variant-steps 56 --big-steps 56 --check \
      --out "$OUT/env_warp.json" 2>&1 | quiet | tee "$OUT/env_warp.log"
    timeout ${T_JAX:-90} python -m benchmarks.env_throughput --engines jax --no-c --variants $D --batches 100 \
      --variant-batches 100 --steps 28 --big-steps 28 --out "$OUT/env_jax.json" 2>&1 | quiet | tee "$OUT/env_jax.log" ;;
  graph)  # Warp's per-step latency at 100 worlds: CUDA-graph capture modes, XLA command buffers, fewer substeps
    G=$D,default_graph_jax,default_graph_none,default_graph_warp_staged,0.016x5_newton4/8_condim3
    timeout ${T_GRAPH:-250} python -m benchmarks.env_throughput --engines warp --no-c --variants $G --batches 100,1700 \
      --variant-batches 100,1700 --steps 56 --variant-steps 56 --out "$OUT/env_graph.json" 2>&1 | quiet | tee "$OUT/env_graph.log"
    XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL" \
    timeout ${T_GRAPH_CB:-150} python -m benchmarks.env_throughput --engines warp --no-c --variants $D,default_graph_jax \
      --batches 100 --variant-batches 100 --steps 56 --variant-steps 56 --out "$OUT/env_graph_cmdbuf.json" 2>&1 | quiet \
      | tee "$OUT/env_graph_cmdbuf.log" ;;
  stock_knobs)  # the stock pipeline's physics at its batch (1,700 worlds: 17 goals x 100) and at 100, knob by knob
    G=stock_0.008x10_newton8/16,stock_graph_jax,stock_graph_none,stock_graph_warp_staged,stock_cap_c16_j256
    G=$G,stock_cap_c32_j384,stock_0.008x10_newton4/8
    timeout ${T_KNOBS:-300} python -m benchmarks.env_throughput --engines warp --no-c --variants $G --batches 1700 \
      --variant-batches 1700,100 --steps 56 --variant-steps 56 --check --check-variants $G \
      --out "$OUT/env_stock_knobs.json" 2>&1 | quiet | tee "$OUT/env_stock_knobs.log" ;;
  profile)  # where the stock step's time goes, stage by stage (MuJoCo Warp directly), at 1,700 and 100 worlds;
             # PLAY= a stock play file for the start states (default: the fixed start)
    # STEP= the physics step (default FrankaKitchen-v1's, the pipeline's); a variant that changes the CCD settings
    # builds the scene's CCD kernels again (~35-55 s each, minutes in all).
    timeout ${T_PROF:-400} python -m benchmarks.warp_profile --scene stock --timestep ${STEP:-0.002} --worlds 1700,100 \
      ${PLAY:+--play "$PLAY"} --trace-depth 6 \
      --variants ${VARIANTS:-default,exclude_untouchable_links,no_contacts} \
      --out "$OUT/warp_profile_stock.json" 2>&1 | quiet | tee "$OUT/warp_profile_stock.log" ;;
  *) echo "usage: engine_suite.sh env|train|stock|core|graph|stock_knobs|profile" >&2; exit 2 ;;
esac
