#!/usr/bin/env bash
# The JAX-side benchmarks on one GPU machine where the package is installed (engine_suite.sh has the engines side
# by side on Warp):
#   OUT=/tmp/out bash benchmarks/jax_suite.sh env      # env throughput on the JAX engine, every physics variant
#   OUT=/tmp/out bash benchmarks/jax_suite.sh ril      # RIL gradient steps/s, XLA defaults and command buffers
#   OUT=/tmp/out bash benchmarks/jax_suite.sh repeat   # where GPU runs stop repeating (benchmarks/repeatability.py)
# Each part writes its JSON and logs under $OUT and fits one 10-minute run.
#
# env: the C MuJoCo reference first, then every MJX (variant, batch) program compiled by $JOBS worker processes
#   while the scripted play data $PLAY is gated in MJX, then the timings one by one. Writes env_throughput.json,
#   env.log, gate.log and the MJX-gated play data play_mjx.npz.
# ril: benchmarks.train_throughput's RIL row (both samplers' searchsorted methods), once with XLA's defaults and once
#   with the while loop captured as a CUDA-graph command buffer, so that the scan's per-step kernel launches are
#   replayed from a graph. Writes ril_speed.json and ril_speed_cmdbuf.json; ~1 minute.
# repeat: three processes of the same comparison member (RIL imitation + one NPG-RPL iteration, 2 seeds, goal (a),
#   paper sizes, the compare runs' flags), each repeating it twice in-process: two with XLA's default
#   (nondeterministic) GPU ops, each compiling afresh (its own new compilation cache, as two machines would), one
#   with --xla_gpu_deterministic_ops=true; then --merge says which digests they share. The three share the GPU at
#   once (no preallocation): one takes over 180 s, mostly compiling on the CPU, so one after another they would not
#   fit 10 minutes; 290 s on an H100, 376 s on an H200. Needs the play data $RPL_DATA. Writes repeat_<tag>.json and
#   .log and repeat.md. REPEAT_RUNS (below) picks the processes and their XLA flags. A CPU check of the part itself:
#     REPEAT_PRESET=tiny REPEAT_ARGS="--physics c" OUT=/tmp/r bash benchmarks/jax_suite.sh repeat
set -u -o pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
if command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$OUT/gpu.txt"
fi
quiet() { grep -v -i warp; }  # Warp's kernel-cache lines
case "${1:-}" in
  env)
    PLAY=${PLAY:-.data/play400_v3_actions.npz}
    gate="python -m experiments.make_play_data --from-data $(printf %q "$PLAY") --verify-mjx"
    gate="$gate --out $(printf %q "$OUT/play_mjx.npz") 2>&1 | grep -v -i warp > $(printf %q "$OUT/gate.log")"
    timeout ${ENV_TIMEOUT:-540} python -m benchmarks.env_throughput --jobs ${JOBS:-14} --beside-compile "$gate" \
      --out "$OUT/env_throughput.json" 2>&1 | quiet > "$OUT/env.log"
    rc=$?
    tail -30 "$OUT/env.log"; tail -5 "$OUT/gate.log" 2>/dev/null
    exit "$rc" ;;
  ril)
    timeout ${T_RIL:-90} python -m benchmarks.train_throughput --skip eval,rrf,multigoal,c \
      --out "$OUT/ril_speed.json" 2>&1 | quiet | tail -2
    XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL \
--xla_gpu_graph_min_graph_size=1" timeout ${T_RIL:-90} python -m benchmarks.train_throughput \
      --skip eval,rrf,multigoal,c --out "$OUT/ril_speed_cmdbuf.json" 2>&1 | quiet | tail -2 ;;
  repeat)
    DATA=${RPL_DATA:-.data/play_c400.npz}
    export XLA_PYTHON_CLIENT_PREALLOCATE=false
    X="--env.reset-noise 0.1 --finetune-log-std -3 --low-reward-timing segment_end --flat-log-std -3"
    caches=$(mktemp -d)  # one new compilation cache per process, removed at the end
    trap 'rm -rf "$caches"' EXIT
    one() {  # TAG [XLA flags]: XLA_FLAGS only when there is a flag (XLA reads a blank value as a file name and aborts)
      local flags="${XLA_FLAGS:-}"; [ -n "${2:-}" ] && flags="${flags:+$flags }$2"
      env ${flags:+XLA_FLAGS="$flags"} JAX_COMPILATION_CACHE_DIR="$caches/$1" timeout ${REPEAT_SECONDS:-480} \
        python -m benchmarks.repeatability --preset ${REPEAT_PRESET:-paper} ${REPEAT_ARGS:-} \
        --methods ${REPEAT_METHODS:-rpl_npg} --seeds 0 1 \
        --goals 'microwave,kettle,light switch,slide cabinet' --iterations 1 --eval-every 1 --eval-rollouts 40 \
        --data.dataset "$DATA" --no-progress $X --tag "$1" --out-dir "$OUT" 2>&1 | quiet > "$OUT/repeat_$1.log"
    }
    # REPEAT_RUNS: one process per word, TAG or TAG:FLAG:FLAG... (its XLA flags)
    # (experiments.common turns deterministic ops on unless XLA_FLAGS names them, so a and b turn them off.)
    NONDET=--xla_gpu_deterministic_ops=false
    RUNS=${REPEAT_RUNS:-a:$NONDET b:$NONDET det:--xla_gpu_deterministic_ops=true}
    TAGS=()
    for spec in $RUNS; do
      tag=${spec%%:*}; flags=""; [[ $spec == *:* ]] && flags=${spec#*:}
      TAGS+=("$tag"); one "$tag" "${flags//:/ }" &
    done
    wait
    for tag in "${TAGS[@]}"; do tail -n 14 "$OUT/repeat_$tag.log"; done
    python -m benchmarks.repeatability --merge $(printf "$OUT/repeat_%s.json " "${TAGS[@]}") 2>&1 | quiet \
      | tee "$OUT/repeat.md" ;;
  *) echo "usage: jax_suite.sh env|ril|repeat" >&2; exit 2 ;;
esac
