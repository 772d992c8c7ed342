#!/usr/bin/env bash
# Add to .whl/ the pure-Python wheels of this project's CLI that the GPU image
# lacks (tyro and the packages it needs; found missing there on 2026-12-14), at the versions installed here, so
# the device header's `pip install --target /tmp/site .whl/*.whl` gives experiments.* their imports.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
# The versions come from the Python that has this project installed (the venv of the README's set-up).
PY=${PYTHON:-python3}
version() { "$PY" -m pip show "$1" 2>/dev/null | sed -n 's/^Version: //p'; }
pkgs=()
for p in tyro docstring-parser typeguard; do
  v=$(version "$p" || true)
  [ -n "$v" ] || { echo "device_wheels.sh: $p is not installed in $PY; activate the project's venv or set PYTHON" >&2; exit 1; }
  pkgs+=("$p==$v")
done
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux2014_x86_64 -d .whl "${pkgs[@]}"
du -sh .whl
