#!/usr/bin/env bash
# One device call of learning runs at the paper's sizes, outputs under $OUT (at most 8 files come back):
#   Table 1 (experiments.imitation: RIL, GCBC-relabel, GCBC; 17 goals x 100 rollouts), then IRIL-RPL on goal (a)
#   from the same RIL policy for as long as RPL_SECONDS allows, killed by timeout if need be (checkpoints and
#   metrics.jsonl survive a kill; the run directory is packed into one tarball).
# Needs the play data at $RPL_DATA (e.g. .data/play400.npz, carried). Start with the device header of
# ../shared/device/prepare.sh.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
DATA=${RPL_DATA:-.data/play400.npz}
export RPL_CACHE=/tmp/rpl_cache
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
timeout ${IMITATION_SECONDS:-240} python -m experiments.imitation --data.dataset "$DATA" --no-progress \
  --run-dir /tmp/runs/imitation --out-dir "$OUT" 2>&1 | grep -v -i warp | tail -40 > "$OUT/imitation.log"
timeout ${RPL_SECONDS:-300} python -m experiments.rpl --preset paper --variant "${RPL_VARIANT:-iril}" \
  --data.dataset "$DATA" --iterations ${RPL_ITERATIONS:-500} --no-video --no-progress \
  --run-dir /tmp/runs/rpl 2>&1 | grep -v -i warp | tail -60 > "$OUT/rpl.log"
tar czf "$OUT/rpl_run.tgz" -C /tmp/runs rpl --exclude='*/checkpoints/*/train_state' 2>/dev/null
cp /tmp/runs/rpl/metrics.jsonl "$OUT/rpl_metrics.jsonl" 2>/dev/null
ls -la "$OUT"
