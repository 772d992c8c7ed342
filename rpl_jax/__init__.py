"""rpl_jax: Relay Policy Learning (Gupta et al., CoRL 2019) in JAX/MJX.

Public names are re-exported here; see README.md for the environment and training APIs.
"""

from rpl_jax._blas import pin_openblas_core

pin_openblas_core()  # before numpy loads OpenBLAS: the same play data on every processor

from rpl_jax.env_mjx import REWARDS, KitchenConfig, KitchenEnv, State
from rpl_jax.c_rollout import evaluate_c, policy_step
from rpl_jax.goals import (ELEMENTS, EVAL_GOALS, PAPER_GOAL_A, SEQUENCES, Goal, make_goal, parse_goal, play_goal,
                           stack_goals)
from rpl_jax.kitchen_model import KitchenModelConfig, build_model
from rpl_jax.networks import (HierarchicalParams, PolicyConfig, PolicyParams, gaussian_kl, gaussian_log_prob,
                              gaussian_sample, hierarchical_act, init_hierarchical, init_policy, policy_act,
                              policy_apply)
from rpl_jax.npg import NPGConfig, conjugate_gradient, dapg_lambda, gae, make_fisher_vector_product, npg_update, whiten
from rpl_jax.relabel import (RelayBatch, RelayData, append_rollouts, make_relay_data, sample_gcbc, sample_high,
                             sample_low)
from rpl_jax.ril import RILConfig, TrainState, make_ril
from rpl_jax.rollout import Rollout, evaluate, flat_rollout, hierarchical_rollout
from rpl_jax.rrf import RRFConfig, RRFState, make_rrf
from rpl_jax.distill import DistillConfig, make_distill
from rpl_jax import baselines
from rpl_jax.multigoal import goal_mesh, init_goals, make_goal_batched, shard_goals
from rpl_jax.value import ValueConfig, ValueState, make_value

__all__ = [
    "baselines",
    "DistillConfig", "RRFConfig", "RRFState", "Rollout", "evaluate", "flat_rollout", "goal_mesh",
    "hierarchical_rollout", "init_goals", "make_distill", "make_goal_batched", "make_rrf", "shard_goals",
    "ELEMENTS", "EVAL_GOALS", "PAPER_GOAL_A", "REWARDS", "SEQUENCES", "Goal", "HierarchicalParams",
    "KitchenConfig", "KitchenEnv", "KitchenModelConfig", "NPGConfig", "PolicyConfig", "PolicyParams", "RILConfig",
    "RelayBatch", "RelayData", "State", "TrainState", "ValueConfig", "ValueState", "append_rollouts", "build_model",
    "conjugate_gradient", "dapg_lambda", "gae", "gaussian_kl", "gaussian_log_prob", "gaussian_sample",
    "hierarchical_act", "init_hierarchical", "init_policy", "make_fisher_vector_product", "make_goal",
    "make_relay_data", "make_ril", "make_value", "npg_update", "parse_goal", "policy_act", "policy_apply",
    "sample_gcbc", "sample_high", "sample_low", "stack_goals", "whiten", "play_goal", "evaluate_c", "policy_step",
]
