"""XLA flags every experiment sets before JAX's backend starts (importing this module sets them).

Each is added unless XLA_FLAGS already names it (the user's choice wins): `--xla_cpu_use_fusion_emitters=false`
(~100x faster MJX kinematics on CPU; no effect on GPU; jaxlib >= 0.11 no longer has it) and
`--xla_gpu_deterministic_ops=true`, so that a GPU run on MJX's JAX engine repeats bit for bit (BENCHMARKS.md,
"Repeatability per engine"; `XLA_FLAGS=--xla_gpu_deterministic_ops=false` turns it off). XLA reads the flags when
its backend starts (first device use), so importing jax before this module is fine; computing is not.
"""

from __future__ import annotations

import os


def _jaxlib_has_fusion_emitter_flag() -> bool:
    """jaxlib 0.11 dropped --xla_cpu_use_fusion_emitters and aborts on unknown XLA flags (the GPU image has it)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


def _default_xla_flag(flag: str) -> None:
    """Appends `--name=value` to XLA_FLAGS unless XLA_FLAGS names the flag already (the user's choice wins).
    XLA reads the flags when its backend starts (first device use), so this must run before any computation."""
    if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


if _jaxlib_has_fusion_emitter_flag():
    _default_xla_flag("--xla_cpu_use_fusion_emitters=false")
_default_xla_flag("--xla_gpu_deterministic_ops=true")
