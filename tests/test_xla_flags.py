"""experiments.xla_flags: importing experiments.common sets the XLA defaults, and a flag the user's XLA_FLAGS
names is left alone (in a child process: the flags are read when the module is first imported)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_importing_common_sets_xla_defaults_the_users_flags_win():
    """Deterministic GPU ops on by default (GPU runs repeat bit for bit); a flag XLA_FLAGS names is left alone."""
    code = "import os, experiments.common; print(os.environ['XLA_FLAGS'])"

    def flags(xla_flags: str | None) -> list[str]:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update({} if xla_flags is None else {"XLA_FLAGS": xla_flags})
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parents[1]).stdout.split()

    assert "--xla_gpu_deterministic_ops=true" in flags(None)
    mine = flags("--xla_gpu_deterministic_ops=false --xla_cpu_use_fusion_emitters=true")
    assert mine[:2] == ["--xla_gpu_deterministic_ops=false", "--xla_cpu_use_fusion_emitters=true"] and len(mine) == 2
