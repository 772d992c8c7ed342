"""Where the drivers' rollouts run, and the one rule that resolves "auto".

"mjx": KitchenEnv (MJX's JAX or Warp engine, on the accelerator); "c": C MuJoCo on the host's cores, on the same
MjModel; "auto": the first on a GPU or TPU and the second on a CPU (MJX's JAX engine is slower there than C MuJoCo).
experiments.evaluate also acts in "reference": gymnasium-robotics' FrankaKitchen-v1 itself (its control loop, its
noise, the stock model and physics; C MuJoCo on the host), the transfer check of a trained policy.
"""

from __future__ import annotations

from typing import Literal, get_args

import jax

Physics = Literal["auto", "mjx", "c"]
PHYSICS = get_args(Physics)
EvalPhysics = Literal["auto", "mjx", "c", "reference"]
EVAL_PHYSICS = get_args(EvalPhysics)


def resolve(physics: str) -> str:
    """"auto" -> "mjx" on an accelerator, "c" on a CPU; any other choice unchanged."""
    if physics != "auto":
        return physics
    return "c" if jax.default_backend() == "cpu" else "mjx"
