#!/usr/bin/env bash
# One device call of RPL fine-tuning at the paper's size on one goal, the variants side by side in separate
# processes, or with SERIAL=1 one after the other for RPL_SECONDS / (number of variants) each (which is better when:
# experiments/device_common.sh).
#   RPL_VARIANTS="iril npg dapg" RPL_DATA=.data/play_closed384.npz RPL_SECONDS=480 bash experiments/gpu_rpl_variants.sh
# An entry LABEL=VARIANT runs VARIANT under the name LABEL with the flags of RPL_EXTRA_LABEL added to RPL_EXTRA's:
#   RPL_VARIANTS="lowstd=iril npg" RPL_EXTRA="--eval-every 5" RPL_EXTRA_lowstd="--finetune-log-std -3" SERIAL=1 ...
# Run on a GPU machine with the package installed and the data file present. A run killed
# by its timeout keeps its metrics.jsonl and its checkpoints (every 10 iterations); what comes back ($OUT, at most 8
# files): <variant>_metrics.jsonl, the logs and run configs in rpl_runs.tgz, and the newest checkpoint of each
# variant whose checkpoint is small enough (npg, dapg) in <variant>_ckpt.tgz, for a --resume in a later call.
set -u
source "$(dirname "$0")/device_common.sh"
VARIANTS=${RPL_VARIANTS:-iril npg dapg}
device_setup "$(echo $VARIANTS | wc -w)" "${RPL_SECONDS:-480}" 0.3
labels=""
for entry in $VARIANTS; do
  v=${entry##*=}; label=${entry%%=*}; extra_var="RPL_EXTRA_$label"; extra="${RPL_EXTRA:-} ${!extra_var:-}"
  labels="$labels $label"
  resume=""
  if [ -f ".data/${label}_ckpt.tgz" ]; then  # a checkpoint carried from an earlier call: continue that run
    mkdir -p "/tmp/runs/rpl_$label" && tar xzf ".data/${label}_ckpt.tgz" -C "/tmp/runs/rpl_$label" && resume="--resume"
  fi
  run() {
    timeout $seconds python -m experiments.rpl --preset paper --variant "$v" --data.dataset "$DATA" \
      --iterations ${RPL_ITERATIONS:-500} --no-video --no-progress $resume $extra --run-dir "/tmp/runs/rpl_$label" \
      2>&1 | grep -v -i warp | tail -60 > "$WORK/rpl_$label.log"
  }
  launch run
done
wait
for v in $labels; do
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
for v in $labels; do echo "== $v"; tail -8 "$WORK/rpl_$v.log"; done
