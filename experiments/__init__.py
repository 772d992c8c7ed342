"""Command-line entry points."""

from rpl_jax._blas import pin_openblas_core

# Before numpy loads OpenBLAS: the same scripted play data on every x86-64 processor (rpl_jax/_blas.py says why).
# Importing rpl_jax here is cheap: its public names load lazily, so mujoco is not yet imported when render_play
# sets MUJOCO_GL.
pin_openblas_core()
