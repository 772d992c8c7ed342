#!/usr/bin/env bash
# One device call of experiments.compare at the paper's per-iteration size (100 rollouts x 280 steps per goal), one
# process per method side by side, each writing compare_<method>.json when its seeds are done, then --merge into one
# table and figure. SERIAL=1: every method in one process, one after the other within CMP_SECONDS (one JAX start,
# and methods of the same initialisation share its training; the report is written after every method, so a
# timeout keeps the methods done; see experiments/device_common.sh for why one process beats several):
#   CMP_METHODS="rpl_iril gcbc_npg dapg_gcbc hiro nearest" CMP_ITERATIONS=4 CMP_EVAL_EVERY=2 \
#     RPL_DATA=.data/play_closed384.npz bash experiments/gpu_compare.sh
# CMP_EXTRA adds flags to every run (e.g. "--finetune-log-std -3").
# Run on a GPU machine with the package installed and the data file present. Times are
# under the other processes' load. Comes back in $OUT: compare_<tag>.{md,png,json} and compare_runs.tgz (logs).
set -u
source "$(dirname "$0")/device_common.sh"
METHODS=${CMP_METHODS:-rpl_iril gcbc_npg dapg_gcbc hiro nearest}
GOALS=${CMP_GOALS:-"microwave,kettle,light switch,slide cabinet|microwave,kettle,bottom burner,slide cabinet|kettle,top burner,light switch,slide cabinet"}
IFS='|' read -r -a goals <<< "$GOALS"
device_setup "$(echo $METHODS | wc -w)" "${CMP_SECONDS:-470}" 0.15
groups=$METHODS
if [ -n "${SERIAL:-}" ]; then groups=all; seconds=${CMP_SECONDS:-470}; fi
for m in $groups; do
  methods=$m
  [ "$m" = all ] && methods=$METHODS
  run() {
    timeout $seconds python -m experiments.compare --preset paper --methods $methods --goals "${goals[@]}" \
      --seeds ${CMP_SEEDS:-0 1} --iterations ${CMP_ITERATIONS:-4} --eval-every ${CMP_EVAL_EVERY:-2} \
      --eval-rollouts ${CMP_EVAL_ROLLOUTS:-40} --data.dataset "$DATA" --no-progress ${CMP_EXTRA:-} --tag "$m" \
      --out-dir "$WORK" \
      2>&1 | grep -v -i warp | tail -40 > "$WORK/compare_$m.log"
  }
  launch run
done
wait
ls "$WORK"/compare_*.json > /dev/null 2>&1 && python -m experiments.compare --merge "$WORK"/compare_*.json \
  --tag "${CMP_TAG:-gpu}" --out-dir "$OUT" 2>&1 | grep -v -i warp | tail -30
tar czf "$OUT/compare_runs.tgz" -C "$WORK" .
for m in $groups; do echo "== $m"; tail -12 "$WORK/compare_$m.log"; done
