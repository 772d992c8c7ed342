#!/usr/bin/env bash
# One device call of RPL fine-tuning at the paper's size on one goal, the variants side by side in separate
# processes, or with SERIAL=1 one after the other for RPL_SECONDS / (number of variants) each. Side by side the
# compiles (~1.5 min each) overlap, but the card is shared badly: on one H200 (2026-12-13) two processes took
# 18.3 s per iteration each against 7.5 s for one alone, so SERIAL=1 wins once a variant's slice passes ~4 min.
#   RPL_VARIANTS="iril npg dapg" RPL_DATA=.data/play_closed384.npz RPL_SECONDS=480 bash experiments/gpu_rpl_variants.sh
# Start with the device header of ../shared/device/prepare.sh (carry .whl, .assets and the data file). A run killed
# by its timeout keeps its metrics.jsonl and its checkpoints (every 10 iterations); what comes back ($OUT, at most 8
# files): <variant>_metrics.jsonl, the logs and run configs in rpl_runs.tgz, and the newest checkpoint of each
# variant whose checkpoint is small enough (npg, dapg) in <variant>_ckpt.tgz, for a --resume in a later call.
set -u
# WORK is not under $OUT, of which at most 8 files come back; the default one is emptied (a warm machine keeps /tmp).
OUT=${OUT:-/tmp/out}; [ -z "${WORK:-}" ] && rm -rf /tmp/rpl_work; WORK=${WORK:-/tmp/rpl_work}; mkdir -p "$WORK" "$OUT"
DATA=${RPL_DATA:-.data/play_closed384.npz}
VARIANTS=${RPL_VARIANTS:-iril npg dapg}
export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache} JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
[ -z "${SERIAL:-}" ] && export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.3}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$WORK/gpu.txt"
n=$(echo $VARIANTS | wc -w)
seconds=${RPL_SECONDS:-480}
[ -n "${SERIAL:-}" ] && seconds=$(( seconds / n ))
for v in $VARIANTS; do
  resume=""
  if [ -f ".data/${v}_ckpt.tgz" ]; then  # a checkpoint carried from an earlier call: continue that run
    mkdir -p "/tmp/runs/rpl_$v" && tar xzf ".data/${v}_ckpt.tgz" -C "/tmp/runs/rpl_$v" && resume="--resume"
  fi
  run() {
    timeout $seconds python -m experiments.rpl --preset paper --variant "$v" --data.dataset "$DATA" \
      --iterations ${RPL_ITERATIONS:-500} --no-video --no-progress $resume ${RPL_EXTRA:-} --run-dir "/tmp/runs/rpl_$v" \
      2>&1 | grep -v -i warp | tail -60 > "$WORK/rpl_$v.log"
  }
  if [ -z "${SERIAL:-}" ]; then run & else run; fi
done
wait
for v in $VARIANTS; do
  cp "/tmp/runs/rpl_$v/metrics.jsonl" "$OUT/${v}_metrics.jsonl" 2>/dev/null
  cp "/tmp/runs/rpl_$v/config.json" "$WORK/rpl_${v}_config.json" 2>/dev/null
  last=$(ls -d /tmp/runs/rpl_$v/checkpoints/*/ 2>/dev/null | sort -V | tail -1)
  if [ -n "$last" ]; then
    du -sm "$last" > "$WORK/rpl_${v}_ckpt_size.txt"
    if [ "$(du -sm "$last" | cut -f1)" -lt 15 ]; then
      tar czf "$OUT/${v}_ckpt.tgz" -C "/tmp/runs/rpl_$v" config.json metrics.jsonl "checkpoints/$(basename "$last")"
    fi
  fi
done
tar czf "$OUT/rpl_runs.tgz" -C "$WORK" .
for v in $VARIANTS; do echo "== $v"; tail -8 "$WORK/rpl_$v.log"; done
