#!/usr/bin/env bash
# Where GPU runs stop repeating (benchmarks/repeatability.py): three processes of the same comparison member
# (RIL imitation + one NPG-RPL iteration, 2 seeds, goal (a), paper sizes, the compare runs' flags), each repeating it
# twice in-process: two with XLA's defaults, each compiling afresh (its own compilation cache, as two machines
# would), one with --xla_gpu_deterministic_ops=true; then --merge says which digests the processes share.
# Start with the device header of ../shared/device/prepare.sh (carry .whl, .assets and the data file); ~6 minutes
# on one H200. Comes back in $OUT: repeat_{a,b,det}.json and repeat.md.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
DATA=${RPL_DATA:-.data/play_c400.npz}
export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache}
X="--env.reset-noise 0.1 --finetune-log-std -3 --low-reward-timing segment_end --flat-log-std -3"
one() {  # TAG [XLA flags]
  JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache_$1 XLA_FLAGS="${XLA_FLAGS:-} ${2:-}" timeout ${REPEAT_SECONDS:-170} \
    python -m benchmarks.repeatability --preset paper --methods ${REPEAT_METHODS:-rpl_npg} --seeds 0 1 \
    --goals 'microwave,kettle,light switch,slide cabinet' --iterations 1 --eval-every 1 --eval-rollouts 40 \
    --data.dataset "$DATA" --no-progress $X --tag "$1" --out-dir "$OUT" 2>&1 | grep -v -i warp | tail -14
}
one a
one b
one det --xla_gpu_deterministic_ops=true
python -m benchmarks.repeatability --merge "$OUT"/repeat_a.json "$OUT"/repeat_b.json "$OUT"/repeat_det.json \
  2>&1 | grep -v -i warp | tee "$OUT/repeat.md"
