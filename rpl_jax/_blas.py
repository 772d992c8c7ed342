"""Pin OpenBLAS's kernels so scripted play data are the same on every x86-64 processor.

The scripted controller's damped least-squares IK (`scripted._Arm`) runs through numpy's bundled OpenBLAS, which is
built with DYNAMIC_ARCH and picks its kernels for the processor it loads on: AVX-512 (SkylakeX) kernels on one
machine and AVX2 ones on another sum in different orders, the contact-rich demos amplify the last-bit differences,
and the same seed gave two datasets on an AVX-512 Intel Xeon and an AMD EPYC, while forcing the Haswell or Zen
kernels on the Xeon reproduced the EPYC's (measured: BENCHMARKS.md, "Play data", "The scripted generator in C
MuJoCo"). OpenBLAS reads OPENBLAS_CORETYPE once, when it is loaded with numpy, so this must run before numpy is first
imported: `rpl_jax/__init__` calls it first thing (and loads nothing else until a public name is used),
`experiments/__init__` imports and calls it, and `benchmarks` imports `experiments`. A value already in the
environment is kept.
"""

import os
import platform
import sys

CORETYPE = "Haswell"  # AVX2: every x86-64 processor of the last decade runs it


def pin_openblas_core() -> bool:
    """Set OPENBLAS_CORETYPE=Haswell on x86-64 unless set; True if the pin is in effect for this process (numpy
    not yet imported, or imported after the same pin)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    if "numpy" in sys.modules and "OPENBLAS_CORETYPE" not in os.environ:
        return False  # too late: this process's kernels are chosen; left unset so its children choose alike
    os.environ.setdefault("OPENBLAS_CORETYPE", CORETYPE)
    return os.environ["OPENBLAS_CORETYPE"] == CORETYPE
