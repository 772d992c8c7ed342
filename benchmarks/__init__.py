"""Benchmarks (run on the device; CPU smoke sizes in tests)."""

import experiments  # noqa: F401 (pins OpenBLAS's kernels before numpy loads; rpl_jax/_blas.py says why)
