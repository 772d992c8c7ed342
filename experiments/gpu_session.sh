#!/usr/bin/env bash
# One device call of learning runs at the paper's sizes:
#   Table 1 (experiments.imitation: RIL, GCBC-relabel, GCBC; 17 goals x 100 rollouts), then IRIL-RPL on goal (a)
#   for as long as RPL_SECONDS allows, killed by timeout if need be (checkpoints and metrics.jsonl survive a kill).
# Needs the play data at $RPL_DATA (e.g. .data/play400.npz, carried). Start with the device header of
# ../shared/device/prepare.sh. Writes logs and results to $WORK (default $OUT/work) and packs them into
# $OUT/learning.tgz (the device returns at most 8 files).
set -u
OUT=${OUT:-/tmp/out}; WORK=${WORK:-$OUT/work}; mkdir -p "$WORK"
DATA=${RPL_DATA:-.data/play400.npz}
export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache}
timeout ${IMITATION_SECONDS:-240} python -m experiments.imitation --data.dataset "$DATA" --no-progress \
  --steps ${IMITATION_STEPS:-10000} --run-dir /tmp/runs/imitation --out-dir "$WORK" 2>&1 | grep -v -i warp \
  | tail -40 > "$WORK/imitation.log"
timeout ${RPL_SECONDS:-300} python -m experiments.rpl --preset paper --variant "${RPL_VARIANT:-iril}" \
  --data.dataset "$DATA" --iterations ${RPL_ITERATIONS:-500} --no-video --no-progress ${RPL_EXTRA:-} \
  --run-dir /tmp/runs/rpl 2>&1 | grep -v -i warp | tail -60 > "$WORK/rpl.log"
cp /tmp/runs/rpl/metrics.jsonl "$WORK/rpl_metrics.jsonl" 2>/dev/null
cp /tmp/runs/rpl/summary.json "$WORK/rpl_summary.json" 2>/dev/null
tar czf "$WORK/rpl_checkpoints.tgz" --exclude='train_state' -C /tmp/runs rpl/checkpoints 2>/dev/null
tar czf "$OUT/learning.tgz" -C "$WORK" . && cp "$WORK"/*.log "$OUT"/ 2>/dev/null
