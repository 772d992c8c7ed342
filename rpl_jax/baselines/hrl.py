"""On-policy goal-conditioned HRL by NPG: HIRO from scratch and pre-train-low-level (paper Sec. 5).

HIRO (Nachum et al. 2018; finetune="both", relative_goals=True): both levels trained from scratch with RRF's segment
structure. The high level outputs a relative goal g every H = 10 steps, the low level sees pi_l(a | s_t, g_t) with
the goal transition g_{t+1} = s_t + g_t - s_{t+1}, i.e. the absolute target A = s_{t_j} + g_{t_j} of the segment
stays fixed and g_t = A - s_t; its reward is r_l(s_{t+1}, A) (HIRO's -||s_t + g_t - s_{t+1}|| is the "euclidean"
kind).

Pre-train-low (finetune="high", relative_goals=False): absolute subgoals exactly as RPL
(`rollout.hierarchical_rollout`), the low level from relay imitation and frozen, the high level fresh
(`pretrain_low_params`) and trained by RRF's semi-MDP high-level update (Eq. 3 without the demo term); RRF has no
high-only mode, this is it.

Both levels go through `pg.level_update`: the low level on `pg.segment_batch` (each H-step segment one episode),
the high level on `pg.decision_batch` (the semi-MDP), exactly the batches RRF builds.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.kitchen_rules import Goal
from rpl_jax.networks import ActFn, HierarchicalParams, init_policy, policy_sample
from rpl_jax.pg import (
    GOAL_REWARDS,
    LOW_REWARDS,
    Functions,
    LevelSettings,
    NPGConfig,
    ValueConfig,
    ValueState,
    batch_goal,
    check_choice,
    check_sizes,
    decision_batch,
    decision_starts,
    episode_metrics,
    goal_reward,
    high_level_metrics,
    level_update,
    make_value,
    mean_return,
    mean_reward,
    mean_segment_return,
    rollout_key,
    segment_batch,
    segment_layout,
    segment_rewards,
)
from rpl_jax.rollout import Rollout, act_rollout, hierarchical_rollout

HRL_FINETUNE = ("both", "high")


def relative_act(params: HierarchicalParams, high_period: int, deterministic: bool = False) -> ActFn:
    """`rollout`'s act protocol with HIRO goals; the carried "subgoal" is the segment's absolute target A."""
    def act(key, state, goal, t, target):
        k_high, k_low = jax.random.split(key)
        delta, high_logp = policy_sample(params.high, k_high, state, goal, deterministic)
        is_high = t % high_period == 0
        target = jnp.where(is_high, state + delta, target)
        action, logp = policy_sample(params.low, k_low, state, target - state, deterministic)
        return action, target, logp, jnp.where(is_high, high_logp, 0.0)

    return act


def hrl_rollout(env: Any, params: HierarchicalParams, key: jax.Array, goal: Goal, num_steps: int,
                high_period: int, relative_goals: bool, deterministic: bool = False) -> Rollout:
    """B hierarchical rollouts with absolute subgoals (= `rollout.hierarchical_rollout`) or HIRO's relative goals.

    With relative goals the high level outputs g_{t_j} at t_j = j H, the low level acts on
    pi_l(a | s_t, g_t) with g_t = s_{t_j} + g_{t_j} - s_t (HIRO's goal transition), and `Rollout.subgoals`
    holds the absolute target s_{t_j} + g_{t_j}, so `low_goals` and `high_actions` recover what each level saw.

    Args:
      env, params, key, goal ([B] leading axis), num_steps (T), high_period (H), deterministic: as
        `rollout.hierarchical_rollout`.
      relative_goals: static; HIRO's parametrisation.

    Returns:
      `Rollout` of T steps.
    """
    if not relative_goals:
        return hierarchical_rollout(env, params, key, goal, num_steps, high_period, deterministic)
    act = relative_act(params, high_period, deterministic)
    high_steps = (jnp.arange(num_steps) % high_period == 0).astype(jnp.float32)
    return act_rollout(env, act, key, goal, num_steps, high_steps)


def low_goals(ro: Rollout, relative_goals: bool) -> jax.Array:
    """[T, B, S] the goal input of the low level at each step (A - s_t with relative goals)."""
    return ro.subgoals - ro.states[:-1] if relative_goals else ro.subgoals


def high_actions(ro: Rollout, starts: jax.Array, relative_goals: bool) -> jax.Array:
    """[J, B, S] the high level's outputs at the decision steps `starts` [J]."""
    sub = ro.subgoals[starts]
    return sub - ro.states[starts] if relative_goals else sub


@dataclasses.dataclass(frozen=True)
class HRLConfig(LevelSettings):
    """On-policy goal-conditioned HRL by NPG (HIRO from scratch; pre-train-low-level).

    Attributes:
      relative_goals: HIRO's relative goals and goal transition (True) or RPL's absolute subgoals.
      finetune: "both" levels (HIRO) or the "high" level only (pre-train-low: the low level stays as given).
      low_reward: r_l(s_{t+1}, target), `pg.low_reward`'s kinds; "euclidean" is HIRO's -||s + g - s'||.
      high_reward: per-step high-level reward, `pg.goal_reward`'s kinds (default RRF's "progress").
      eps: threshold of the sparse and element-wise rewards.
      num_rollouts: B (100).
      num_steps: T (280).
      high_period: H, steps per high-level decision and the low-level horizon (HIRO: 10).
      npg: NPG settings of the low level.
      npg_high: of the high level; None uses `npg`.
      low_value: None is ValueConfig(time_scale=H) (steps to go in the segment), as RRF's.
      high_value: None is ValueConfig(time_scale=T).
    """

    relative_goals: bool = True
    finetune: str = "both"
    low_reward: str = "euclidean"
    high_reward: str = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    high_period: int = 10
    npg: NPGConfig = NPGConfig()  # noqa: RUF009 (frozen)
    npg_high: NPGConfig | None = None
    low_value: ValueConfig | None = None
    high_value: ValueConfig | None = None

    def __post_init__(self):
        check_choice("finetune", self.finetune, HRL_FINETUNE)
        check_choice("low_reward", self.low_reward, LOW_REWARDS)
        check_choice("high_reward", self.high_reward, GOAL_REWARDS)
        check_sizes(self, ("num_rollouts", "num_steps", "high_period"))


@struct.dataclass
class HRLState:
    """Attributes: params (`HierarchicalParams`), value_low (None when only the high level trains),
    value_high, goal, iteration [] int32."""

    params: HierarchicalParams
    value_low: ValueState | None
    value_high: ValueState
    goal: Goal
    iteration: jax.Array


def pretrain_low_params(key: jax.Array, ril_params: HierarchicalParams) -> HierarchicalParams:
    """Pre-train-low's start: the imitation low level and a fresh high level of the same shape. The fresh one
    keeps the imitation's normaliser (demo-state statistics, not learnt behaviour), so its first subgoals are
    near the mean demo state rather than at the origin of joint space."""
    high = init_policy(key, ril_params.high.config, ril_params.high.normalizer)
    return ril_params.replace(high=high)


def init_hrl_state(config: HRLConfig, key: jax.Array, params: HierarchicalParams, goal: Goal | None) -> HRLState:
    """Iteration 0: `params` as given, fresh value baselines from split(key) (low, high) as `rrf.init_state`'s (the
    low one only with finetune="both")."""
    if goal is None:
        raise ValueError("no goal: pass one to make_hrl or to init")
    k_low, k_high = jax.random.split(key)
    low_in = params.low.config.obs_dim + params.low.config.goal_dim
    high_in = params.high.config.obs_dim + params.high.config.goal_dim
    train_low = config.finetune == "both"
    return HRLState(params=params,
                    value_low=make_value(config.low_value_config).init(k_low, low_in) if train_low else None,
                    value_high=make_value(config.high_value_config).init(k_high, high_in), goal=goal,
                    iteration=jnp.zeros((), jnp.int32))


def hrl_update(config: HRLConfig, state: HRLState, ro: Rollout, key: jax.Array) -> tuple[HRLState, dict[str, jax.Array]]:
    """One NPG step of the high level (and of the low level with finetune="both") on B rollouts of T steps made with
    `rollout_key(key)`. Keys: level keys split(key, 3)[1] (low), [2] (high), each refitting its value with
    split(level key)[1].

    Returns:
      (state, metrics "hrl/*" of `pg.episode_metrics`, "hrl/low_reward" (mean per valid step), "hrl/low_return"
      (per segment), "hrl/high_return" (per episode), "hrl/iteration", "npg_high/*", "value_high/*", and "npg/*",
      "value/*" of the low level with finetune="both").
    """
    _, k_low, k_high = jax.random.split(key, 3)
    h, rel = config.high_period, config.relative_goals
    seg_last = segment_layout(config.num_steps, h).last
    ok = ro.valid * (1.0 - ro.invalid)
    r_low = segment_rewards(config.low_reward, "step", config.eps, ro.states[1:], ro.subgoals, ok, seg_last)
    metrics = {"hrl/low_reward": mean_reward(r_low, ro.valid),
               "hrl/low_return": mean_segment_return(r_low, ro.valid, seg_last)}
    params, value_low = state.params, state.value_low
    if config.finetune == "both":
        low, value_low, low_metrics = level_update(
            config.npg, make_value(config.low_value_config), params.low, value_low,
            segment_batch(ro, low_goals(ro, rel), r_low, h), jax.random.split(k_low)[1], state.iteration)
        metrics.update(low_metrics)
        params = params.replace(low=low)

    gamma = config.high_npg_config.gamma
    r_high = goal_reward(config.high_reward, config.eps, ro) * ro.valid
    batch = decision_batch(ro, state.goal.state, r_high, h, gamma)
    batch = batch.replace(actions=high_actions(ro, decision_starts(config.num_steps, h), rel))
    high, value_high, high_metrics = level_update(
        config.high_npg_config, make_value(config.high_value_config), state.params.high, state.value_high, batch,
        jax.random.split(k_high)[1], state.iteration, gamma=gamma**h)
    metrics.update(high_level_metrics(high_metrics))
    metrics["hrl/high_return"] = mean_return(batch.rewards, batch.valid)
    metrics.update(episode_metrics(ro, "hrl"))
    metrics["hrl/iteration"] = state.iteration.astype(jnp.float32)
    new = state.replace(params=params.replace(high=high), value_low=value_low, value_high=value_high,
                        iteration=state.iteration + 1)
    return new, metrics


def hrl_train_iteration(env: Any, config: HRLConfig, state: HRLState,
                        key: jax.Array) -> tuple[HRLState, dict[str, jax.Array]]:
    """B `hrl_rollout`s of T steps on the state's goal from `rollout_key(key)`, then `hrl_update`."""
    ro = hrl_rollout(env, state.params, rollout_key(key), batch_goal(state.goal, config.num_rollouts),
                     config.num_steps, config.high_period, config.relative_goals)
    return hrl_update(config, state, ro, key)


def make_hrl(env: Any, config: HRLConfig, goal: Goal | None = None) -> Functions:
    """HIRO / pre-train-low fine-tuning for `env` and `config`.

    The low level (finetune="both") is updated as RRF's (Eq. 2 without demos): reward on the segment's
    target, each H-step segment one low-level episode. The high level as RRF's finetune="both" (Eq. 3
    without demos): one decision per segment, discounted segment rewards, gamma^H between decisions; both through
    the batches and `pg.level_update` RRF uses.

    Returns:
      `pg.Functions` with
        init(key, params, goal=None) -> HRLState.
        train_iteration(state, key) -> (state, metrics): `hrl_train_iteration`, metrics as `hrl_update`'s.
        update(state, rollout, key): the same without the rollout.
    """
    default_goal = goal

    def init(key: jax.Array, params: HierarchicalParams, goal: Goal | None = None) -> HRLState:
        return init_hrl_state(config, key, params, default_goal if goal is None else goal)

    def train_iteration(state: HRLState, key: jax.Array):
        return hrl_train_iteration(env, config, state, key)

    def update(state: HRLState, ro: Rollout, key: jax.Array):
        return hrl_update(config, state, ro, key)

    return Functions(init=init, train_iteration=train_iteration, update=update)
