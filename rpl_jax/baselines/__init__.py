"""The fine-tuning baselines of paper Section 5 (Fig. 5) and Appendix C, built from RPL's own pieces.

Every baseline runs in the same env with the same rollouts (`rollout`), the same policy-gradient level update,
value baselines, rewards, batches and metrics as RRF (`pg`) and the same relay data (`relabel`); only what
makes the baseline a baseline is in this package, one module per family:

* `flat`: flat fine-tuning, BC + NPG, GCBC + NPG, DAPG-BC, DAPG-GCBC (`make_flat_finetune`).
* `oracle`: hierarchical imitation from the oracle segmentation of Appendix C (`oracle_segments`,
  `make_oracle_data`, `make_oracle_ril`), then fine-tuned by RRF itself (`rrf.make_rrf`) every `oracle_period` steps.
* `hrl`: on-policy HIRO from scratch and pre-train-low-level by NPG (`make_hrl`, `hrl_rollout`).
* `nearest`: nearest-neighbour open-loop replay (`nearest_neighbour_actions`, `replay_rollout`).

Every name is re-exported here (`from rpl_jax.baselines import make_hrl`), with the shared pieces of `pg` the
baselines' callers use (`goal_reward`, `episode_metrics`, `semi_mdp_rewards`, `level_update`, `rollout_key`,
`Functions`). Nothing is jitted here; callers jit. Every state is a flax.struct dataclass, so
`jax.vmap(train_iteration)` over stacked states trains K goals at once, as `rrf`'s.
"""

from __future__ import annotations

from typing import Any

from rpl_jax.baselines.flat import (
    FLAT_VARIANTS,
    FlatConfig,
    FlatState,
    make_flat_finetune,
    restored_flat_state,
    stored_flat_state,
)
from rpl_jax.baselines.hrl import (
    HRL_FINETUNE,
    HRLConfig,
    HRLState,
    high_actions,
    hrl_rollout,
    low_goals,
    make_hrl,
    pretrain_low_params,
    relative_act,
)
from rpl_jax.baselines.nearest import (
    demo_end_states,
    element_entry_mask,
    nearest_neighbour_actions,
    replay_rollout,
)
from rpl_jax.baselines.oracle import (
    ORACLE_ELEMENTS,
    OracleData,
    make_oracle_data,
    make_oracle_ril,
    oracle_next_split,
    oracle_period,
    oracle_segments,
    sample_oracle_high,
    sample_oracle_low,
)
from rpl_jax.pg import (
    GOAL_REWARDS,
    Functions,
    episode_metrics,
    goal_reward,
    level_update,
    rollout_key,
    semi_mdp_rewards,
)
from rpl_jax.networks import ActFn, flat_act_fn, relay_act_fn


def act_fn(kind: str, params: Any, high_period: int = 0, deterministic: bool = False) -> ActFn:
    """One world's act of a baseline's policy in the rollouts' protocol (`networks.ActFn`), (key, state, goal, t,
    carried subgoal) -> (action, subgoal, log_prob, high_log_prob): kind "flat", "hierarchical" (absolute subgoals every
    high_period steps, RPL's) or "relative" (HIRO's goal transition; the carried subgoal is the absolute
    target). For stepping the same policy outside MJX (`c_rollout.sample_step(act_of=...)`)."""
    if kind == "flat":
        return flat_act_fn(params, deterministic)
    if kind == "hierarchical":
        return relay_act_fn(params, high_period, deterministic)
    if kind == "relative":
        return relative_act(params, high_period, deterministic)
    raise ValueError(f"act kind must be one of flat, hierarchical, relative, got {kind!r}")


__all__ = [
    "FLAT_VARIANTS", "GOAL_REWARDS", "HRL_FINETUNE", "ORACLE_ELEMENTS", "FlatConfig", "FlatState", "Functions",
    "HRLConfig", "HRLState", "OracleData", "act_fn", "demo_end_states", "element_entry_mask", "episode_metrics",
    "goal_reward", "high_actions", "hrl_rollout", "level_update", "low_goals", "make_flat_finetune", "make_hrl",
    "make_oracle_data", "make_oracle_ril", "nearest_neighbour_actions", "oracle_next_split", "oracle_period",
    "oracle_segments", "pretrain_low_params", "relative_act", "replay_rollout", "restored_flat_state", "rollout_key",
    "sample_oracle_high", "stored_flat_state",
    "sample_oracle_low", "semi_mdp_rewards",
]
