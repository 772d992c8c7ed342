# Shared set-up of the device-call scripts (sourced by gpu_rpl_variants.sh and gpu_compare.sh). Before the first
# call on a GPU machine with the package installed: bash experiments/device_wheels.sh (tyro is not in the GPU image; run it with
# the project's venv active or PYTHON=path/to/its/python).
#   device_setup JOBS SECONDS MEM_FRACTION   sets OUT, WORK, DATA, the caches and `seconds` (each job's time limit)
#   launch CMD...                            runs CMD in the background, or in the foreground with SERIAL=1
# WORK is not under $OUT, of which at most 8 files come back; the default one is emptied (a warm machine keeps /tmp).
# Side by side (the default) one card serves the jobs at once; SERIAL=1 runs them one after the other, each for
# SECONDS / JOBS: on one H200 (2026-12-13) two processes took 18.3 s per RPL iteration each against 7.5 s for one
# alone, but each serial job pays its own compile (~1.5 min).
device_setup() {
  OUT=${OUT:-/tmp/out}
  [ -z "${WORK:-}" ] && rm -rf /tmp/rpl_work
  WORK=${WORK:-/tmp/rpl_work}
  mkdir -p "$WORK" "$OUT"
  DATA=${RPL_DATA:-.data/play_closed384.npz}
  export RPL_CACHE=${RPL_CACHE:-/tmp/rpl_cache} JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
  [ -z "${SERIAL:-}" ] && export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-$3}
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$WORK/gpu.txt"
  seconds=$2
  [ -n "${SERIAL:-}" ] && seconds=$(( $2 / $1 ))
  return 0
}

launch() {
  if [ -z "${SERIAL:-}" ]; then "$@" & else "$@"; fi
}
