"""rpl_jax: Relay Policy Learning (Gupta et al., CoRL 2019) in JAX/MJX.

Public names are re-exported here; see README.md for the environment and training APIs. They load on first use
(PEP 562 `__getattr__`): `import rpl_jax` alone pins OpenBLAS and imports neither jax nor mujoco, so a process that
needs one module (the video's render child, `experiments/__init__`) does not pay for all of them.
"""

import importlib

from rpl_jax._blas import pin_openblas_core

pin_openblas_core()  # before numpy loads OpenBLAS: the same play data on every processor

# Public name -> the module that defines it.
_EXPORTS = {
    "env_mjx": ("REWARDS", "KitchenConfig", "KitchenEnv", "State"),
    "c_rollout": ("evaluate_c", "policy_step"),
    "kitchen_model": ("KitchenModelConfig", "build_model"),
    "kitchen_rules": ("ELEMENTS", "EVAL_GOALS", "PAPER_GOAL_A", "SEQUENCES", "Goal", "make_goal", "parse_goal",
                      "play_goal", "stack_goals"),
    "networks": ("HierarchicalParams", "PolicyConfig", "PolicyParams", "gaussian_kl", "gaussian_log_prob",
                 "gaussian_sample", "hierarchical_act", "hierarchical_sample", "init_hierarchical", "init_policy",
                 "policy_act", "policy_apply", "policy_sample"),
    "pg": ("NPGConfig", "ValueConfig", "ValueState", "conjugate_gradient", "dapg_lambda", "gae",
           "make_fisher_vector_product", "make_value", "npg_update", "whiten"),
    "relabel": ("RelayBatch", "RelayData", "append_rollouts", "make_relay_data", "sample_gcbc", "sample_high",
                "sample_low"),
    "ril": ("RILConfig", "TrainState", "make_ril"),
    "rollout": ("Rollout", "evaluate", "flat_rollout", "hierarchical_rollout"),
    "rrf": ("RRFConfig", "RRFState", "make_rrf"),
    "distill": ("DistillConfig", "make_distill"),
    "train": ("goal_mesh", "init_goals", "make_goal_batched", "shard_goals"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
_SUBMODULES = ("baselines", "pg")  # re-exported as modules

__all__ = [*_SUBMODULES, *_MODULE_OF]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
