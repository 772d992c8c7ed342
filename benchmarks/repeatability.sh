#!/usr/bin/env bash
# Where GPU runs stop repeating (benchmarks/repeatability.py): three processes of the same comparison member
# (RIL imitation + one NPG-RPL iteration, 2 seeds, goal (a), paper sizes, the compare runs' flags), each repeating
# it twice in-process: two with XLA's default (nondeterministic) GPU ops, each compiling afresh (its own compilation
# cache, as two machines would), one with --xla_gpu_deterministic_ops=true; then --merge says which digests they
# share.
# The three share the GPU at once (no preallocation): one process takes over 180 s, mostly compiling on the CPU,
# so one after another they would not fit a 600 s device call.
# Run on a GPU machine with the package installed and the data file present; 290 s on an
# H100, 376 s on an H200. Comes back in $OUT: repeat_<tag>.json and .log, and repeat.md. REPEAT_RUNS (below) picks
# the processes and their XLA flags. A CPU check of the script itself:
#   REPEAT_PRESET=tiny REPEAT_ARGS="--physics c" OUT=/tmp/r bash benchmarks/repeatability.sh
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
DATA=${RPL_DATA:-.data/play_c400.npz}
export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache} XLA_PYTHON_CLIENT_PREALLOCATE=false
X="--env.reset-noise 0.1 --finetune-log-std -3 --low-reward-timing segment_end --flat-log-std -3"
one() {  # TAG [XLA flags]: XLA_FLAGS only when there is a flag (XLA reads a blank value as a file name and aborts)
  local flags="${XLA_FLAGS:-}"; [ -n "${2:-}" ] && flags="${flags:+$flags }$2"
  env ${flags:+XLA_FLAGS="$flags"} JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache_$1 timeout ${REPEAT_SECONDS:-480} \
    python -m benchmarks.repeatability --preset ${REPEAT_PRESET:-paper} ${REPEAT_ARGS:-} \
    --methods ${REPEAT_METHODS:-rpl_npg} --seeds 0 1 \
    --goals 'microwave,kettle,light switch,slide cabinet' --iterations 1 --eval-every 1 --eval-rollouts 40 \
    --data.dataset "$DATA" --no-progress $X --tag "$1" --out-dir "$OUT" 2>&1 | grep -v -i warp > "$OUT/repeat_$1.log"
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
python -m benchmarks.repeatability --merge $(printf "$OUT/repeat_%s.json " "${TAGS[@]}") 2>&1 | grep -v -i warp \
  | tee "$OUT/repeat.md"
