"""Test-wide settings: CPU JAX, and XLA's CPU fusion emitters off (MJX kinematics ~100x faster on CPU)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
