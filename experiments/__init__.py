"""Command-line entry points."""

import os as _os
import platform as _platform

# Before numpy loads OpenBLAS: the same scripted play data on every x86-64 processor (rpl_jax/_blas.py says why;
# its pin is repeated, not imported, because importing rpl_jax loads mujoco before render_play sets MUJOCO_GL).
if _platform.machine().lower() in ("x86_64", "amd64"):
    _os.environ.setdefault("OPENBLAS_CORETYPE", "Haswell")
