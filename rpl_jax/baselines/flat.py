"""Flat fine-tuning (paper Sec. 5 baselines 1-4): BC + NPG, GCBC + NPG, DAPG-BC, DAPG-GCBC.

A flat goal-conditioned policy pi(a | s, g) (the low-level network, same size) on the compound goal g,
`rollout.flat_rollout`, NPG on a reward of the compound goal (`pg.goal_reward`); with variant "dapg" plus
lambda_k E_D[grad log pi] on `relabel.sample_gcbc` draws (relabel=False: the demo's final state as goal, DAPG-BC;
relabel=True: relabelled goals, DAPG-GCBC). BC + NPG and GCBC + NPG are variant "npg" from the two imitation
initialisations (`ril` methods "gcbc" and "gcbc_relabel"). The update is `pg.level_update` on `pg.segment_batch`
with one segment of T steps: the episode's end is terminal and the value's time feature is the steps to go.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.kitchen_rules import Goal
from rpl_jax.networks import PolicyParams, set_log_std
from rpl_jax.pg import (
    GOAL_REWARDS,
    Functions,
    NPGConfig,
    ValueConfig,
    ValueState,
    batch_goal,
    check_choice,
    check_sizes,
    demo_batch,
    episode_metrics,
    goal_reward,
    level_update,
    make_value,
    mean_return,
    mean_reward,
    rollout_key,
    segment_batch,
)
from rpl_jax.relabel import RelayData, sample_gcbc
from rpl_jax.rollout import Rollout, flat_rollout

FLAT_VARIANTS = ("npg", "dapg")


@dataclasses.dataclass(frozen=True)
class FlatConfig:
    """Fine-tuning of a flat goal-conditioned policy on one compound goal (paper Sec. 5 baselines 1-4).

    Attributes:
      variant: "npg" (BC/GCBC + fine-tuning) or "dapg" (DAPG-BC / DAPG-GCBC: + the demo likelihood term).
      relabel: the DAPG demo tuples: relabelled goals s_{t+w} (GCBC) or the demo's final state (BC).
      gcbc_window: relabelling window of the DAPG demo tuples (None: the rest of the demo, as `ril`'s GCBC).
      reward: compound-goal reward, `pg.goal_reward`'s kinds. The default "progress" is RRF's high-level reward:
        the flat policy has no subgoals, so the compound goal is its only reward; "sparse" on the full goal
        state also asks the arm to return to the goal's (arbitrary) arm pose, which the success test does not.
      eps: threshold of the sparse and element-wise rewards.
      num_rollouts: B per iteration (100, as RRF).
      num_steps: T (280).
      npg: NPG/DAPG settings.
      value: value baseline; None is ValueConfig(time_scale=T) (time feature: steps to go in the episode).
      demo_batch_size: demo tuples per DAPG term.
      finetune_log_std: set the policy's log-std parameter to this at `init` (floored at min_log_std), as
        `RRFConfig.finetune_log_std` does for the relay low level; None keeps the imitation's.
    """

    variant: str = "npg"
    relabel: bool = True
    gcbc_window: int | None = None
    reward: str = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    npg: NPGConfig = NPGConfig()  # noqa: RUF009 (frozen)
    value: ValueConfig | None = None
    demo_batch_size: int = 128
    finetune_log_std: float | None = None

    def __post_init__(self):
        check_choice("variant", self.variant, FLAT_VARIANTS)
        check_choice("reward", self.reward, GOAL_REWARDS)
        check_sizes(self, ("num_rollouts", "num_steps", "demo_batch_size"))

    @property
    def value_config(self) -> ValueConfig:
        """The value baseline (`value`, else ValueConfig(time_scale=T))."""
        return self.value or ValueConfig(time_scale=float(self.num_steps))


@struct.dataclass
class FlatState:
    """Attributes: params (flat `PolicyParams`), value (`ValueState`), relay_data (None for NPG), goal,
    iteration [] int32."""

    params: PolicyParams
    value: ValueState
    relay_data: RelayData | None
    goal: Goal
    iteration: jax.Array


def stored_flat_state(state: FlatState) -> FlatState:
    """What a checkpoint needs of `state` (as `rrf.stored_state`): everything but DAPG's relay data, the demos,
    never written to, which `init` rebuilds identically from the same play data. Stacked states [M, ...] too."""
    return state.replace(relay_data=None)


def restored_flat_state(stored: FlatState, fresh: FlatState) -> FlatState:
    """Inverse of `stored_flat_state`: the relay data taken from `fresh` (init's state)."""
    return stored.replace(relay_data=fresh.relay_data)


def init_flat_state(config: FlatConfig, key: jax.Array, params: PolicyParams, relay_data: RelayData | None,
                    goal: Goal | None) -> FlatState:
    """Iteration 0: `params` (log-std reset by `finetune_log_std`), a fresh value baseline from `key`, the relay
    data for "dapg" (None for "npg")."""
    if goal is None:
        raise ValueError("no goal: pass one to make_flat_finetune or to init")
    uses_demos = config.variant == "dapg"
    if uses_demos and relay_data is None:
        raise ValueError("variant 'dapg' needs relay_data for its demo term")
    if config.finetune_log_std is not None:
        params = set_log_std(params, config.finetune_log_std)
    obs_dim = params.config.obs_dim + params.config.goal_dim
    return FlatState(params=params, value=make_value(config.value_config).init(key, obs_dim),
                     relay_data=relay_data if uses_demos else None, goal=goal, iteration=jnp.zeros((), jnp.int32))


def flat_update(config: FlatConfig, state: FlatState, ro: Rollout,
                key: jax.Array) -> tuple[FlatState, dict[str, jax.Array]]:
    """One NPG/DAPG step on B flat rollouts of T steps made with `rollout_key(key)`; the update draws the demo
    batch from split(key, 3)[1] and refits the value with split(key, 3)[2].

    Returns:
      (state, metrics "flat/*" of `pg.episode_metrics`, "flat/reward" (mean per valid step), "flat/return" (per
      episode), "flat/iteration", "npg/*", "value/*").
    """
    _, k_demo, k_value = jax.random.split(key, 3)
    ok = ro.valid * (1.0 - ro.invalid)
    rewards = goal_reward(config.reward, config.eps, ro) * ok
    batch = segment_batch(ro, ro.subgoals, rewards, config.num_steps)  # subgoals: the goal at every step
    demos = None
    if config.variant == "dapg":
        demos = demo_batch(sample_gcbc(k_demo, state.relay_data, config.demo_batch_size, relabel=config.relabel,
                                       window=config.gcbc_window))
    params, value, metrics = level_update(config.npg, make_value(config.value_config), state.params, state.value,
                                          batch, k_value, state.iteration, demos=demos)
    metrics.update(episode_metrics(ro, "flat"))
    metrics.update({
        "flat/reward": mean_reward(rewards, ro.valid),
        "flat/return": mean_return(rewards, ro.valid),
        "flat/iteration": state.iteration.astype(jnp.float32),
    })
    return state.replace(params=params, value=value, iteration=state.iteration + 1), metrics


def flat_train_iteration(env: Any, config: FlatConfig, state: FlatState,
                         key: jax.Array) -> tuple[FlatState, dict[str, jax.Array]]:
    """B flat rollouts of T steps on the state's goal from `rollout_key(key)`, then `flat_update`."""
    ro = flat_rollout(env, state.params, rollout_key(key), batch_goal(state.goal, config.num_rollouts),
                      config.num_steps, deterministic=False)
    return flat_update(config, state, ro, key)


def make_flat_finetune(env: Any, config: FlatConfig, goal: Goal | None = None) -> Functions:
    """Flat fine-tuning for `env` and `config`.

    Returns:
      `pg.Functions` with
        init(key, params, relay_data=None, goal=None) -> FlatState: params is the flat `PolicyParams` (a
          `ril` GCBC policy); relay_data is required for "dapg".
        train_iteration(state, key) -> (state, metrics): B flat rollouts of T steps on the goal, rewards
          `pg.goal_reward`, GAE with the episode's end terminal, NPG/DAPG step, value refit (`flat_update`).
        update(state, rollout, key): the same without the rollout.
    """
    default_goal = goal

    def init(key: jax.Array, params: PolicyParams, relay_data: RelayData | None = None,
             goal: Goal | None = None) -> FlatState:
        return init_flat_state(config, key, params, relay_data, default_goal if goal is None else goal)

    def train_iteration(state: FlatState, key: jax.Array):
        return flat_train_iteration(env, config, state, key)

    def update(state: FlatState, ro: Rollout, key: jax.Array):
        return flat_update(config, state, ro, key)

    return Functions(init=init, train_iteration=train_iteration, update=update)
