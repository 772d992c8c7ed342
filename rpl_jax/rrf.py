"""Relay reinforcement fine-tuning (paper Sec. 4.3, Eq. 2-3, Algorithm 1's loop) as one pure iteration.

One `train_iteration` for one compound goal:

1. B x T on-policy rollouts of the relay policy (`rollout.hierarchical_rollout`, subgoal every H steps).
2. IRIL only: the rollouts are relay-relabelled by appending them to the RelayData ring buffer
   (Algorithm 1 line 5, before the update, so this iteration's DAPG term already sees them; `append_iril_rollouts`).
3. Low level (Eq. 2, `update_low`): reward r_l(s_{t+1}, subgoal_t) on the commanded subgoal, GAE, whitened
   advantages, an NPG step; for DAPG/IRIL plus lambda_l E_{D_l}[grad log pi_l] on `sample_low` draws; value refit.
4. High level (Eq. 3, finetune="both", `update_high`): one decision per H-step segment, reward from progress on the
   compound goal, its own GAE, NPG (+ DAPG on `sample_high` draws) and value refit.

Steps 3 and 4 are `pg.level_update` on `pg.segment_batch` and `pg.decision_batch`, the update every baseline uses.

Low-level horizon. Each H-step segment is one low-level episode: the low level is asked to reach the
segment's subgoal within H steps, and what happens after the high level switches to another subgoal is not
its return. So the segment's last step is terminal for the low-level GAE (no bootstrap across the switch),
the paper's "low-level horizon 30". The low-level value sees the steps left in the segment as its time
feature (not the episode time): that is what its fixed-horizon return depends on, and it also covers the
shorter last segment (280 = 9 x 30 + 10).

High level. The high level makes J = ceil(T / H) decisions per episode, a semi-MDP: a decision's reward is
the discounted sum sum_k gamma^k r_h(t_j + k) over its segment and decisions are discounted by gamma^H, so
the high level optimises the same per-step discounted objective as a flat policy would. The end of the
T-step episode is terminal for both levels (a fixed-horizon task; the values see time to go).

Rewards are computed on observed states (what the policy sees; the kitchen's observation noise is < 1e-3
on the robot), the env's own reward is used only by high_reward="env".

PRNG keys of an iteration key K: the rollout draws from `rollout_key(K)` = split(K)[0]; the update splits
split(K)[1] into (low, high) level keys, and each level's key into (demo batch, value refit).

`make_rrf(env, config, goal)` returns pure `init`, `train_iteration` and `update` (steps 2-4 on a given `Rollout`,
e.g. one stepped by C MuJoCo on a CPU: `c_rollout.hierarchical_rollout_c`), which bind `config` (and `env`) to the
module's named functions `init_state`, `train_iteration` and `update`; nothing is jitted here. The goal is part of
`RRFState`, so `jax.vmap(train_iteration)` over stacked states trains K goals at once.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.kitchen_rules import Goal
from rpl_jax.networks import HierarchicalParams, PolicyParams, set_log_std
from rpl_jax.pg import (
    HIGH_REWARDS,
    LOW_REWARDS,
    LOW_REWARD_TIMINGS,
    Functions,
    HighReward,
    LevelSettings,
    LowReward,
    LowRewardTiming,
    NPGConfig,
    ValueConfig,
    ValueState,
    batch_goal,
    check_choice,
    check_sizes,
    decision_batch,
    demo_batch,
    episode_metrics,
    goal_reward,
    high_level_metrics,
    level_update,
    low_reward,
    make_value,
    mean_return,
    mean_reward,
    mean_segment_return,
    rollout_key,
    segment_batch,
    segment_layout,
    segment_rewards,
)
from rpl_jax.relabel import RelayData, append_rollouts, make_relay_data, sample_high, sample_low
from rpl_jax.rollout import Rollout, hierarchical_rollout

Variant = Literal["npg", "dapg", "iril"]
Finetune = Literal["low", "both"]
HighRollout = Literal["sample", "mean"]
VARIANTS, FINETUNE, HIGH_ROLLOUTS = get_args(Variant), get_args(Finetune), get_args(HighRollout)
# The method interface of `pg` (init, train_iteration, update), under RRF's name.
RRFFunctions = Functions


@dataclasses.dataclass(frozen=True)
class RRFConfig(LevelSettings):
    """Hyperparameters of relay reinforcement fine-tuning (paper Sec. 4.3 and Appendix A-B).

    Attributes:
      variant: "npg" (NPG-RPL), "dapg" (DAPG-RPL: + the demo likelihood term), "iril" (IRIL-RPL: DAPG and
        the on-policy rollouts relay-relabelled into the demo pool every iteration).
      finetune: "low" (the paper's choice) or "both" levels.
      low_reward: "sparse" 1(||s - g||_2 < eps) on the commanded subgoal g (the paper's), "euclidean"
        -||s - g||_2, "elementwise" sum over the 7 scene elements of 1(||s[idx] - g[idx]|| < eps), robot
        excluded (Appendix B).
      low_reward_timing: "step" pays `low_reward` at every step of a segment (the paper's reading); "segment_end"
        only at the segment's last step, i.e. for where the low level is when the high level commands the next
        subgoal. On the play data, the per-step sparse reward pays a low level that parks the arm at the subgoal's
        arm pose without touching anything more than the demos' own behaviour earns; paid at the segment's end it
        ranks the demos first (`benchmarks/reward_alignment.py`; BENCHMARKS.md, "What the low level's subgoal
        reward pays for").
      high_reward: "progress" the per-step increase of the env's step completion of the compound goal
        (sums to final minus initial completion), or "env" the env's own reward. The paper does not
        specify r_h.
      eps: threshold of the sparse and element-wise rewards (0.3).
      num_rollouts: B rollouts per iteration (100).
      num_steps: T, path length (280).
      high_period: H, steps per subgoal and the low-level horizon (30).
      npg: NPG/DAPG update of the low level (gamma, GAE lambda, delta, lambda_l schedule).
      npg_high: the same for the high level; None uses `npg`.
      low_value: value baseline of the low level; None is ValueConfig(time_scale=H), because its time
        feature is steps-to-go in a segment (<= H), and mjrl's 1000 scale would make it vanish.
      high_value: the high level's; None is ValueConfig(time_scale=T).
      demo_batch_size: relay-relabelled demo tuples per DAPG term and level.
      iril_capacity: IRIL rollout slots in the RelayData ring buffer (>= num_rollouts).
      w_low: W_l of the DAPG/IRIL low samples and the high level's subgoal offset; None uses the
        RelayData's own.
      w_high: W_h of the high-level samples; None uses the RelayData's own.
      finetune_log_std: set the log-std parameter of the fine-tuned level(s) to this at `init` (floored at the
        policy's min_log_std); None keeps the imitation policy's. NPG moves the means far more than the
        log-std, so this sets the exploration noise of the whole run.
      high_rollout: how the high level acts in the training rollouts: "sample" (on-policy, as the paper) or
        "mean" (finetune="low" only): its subgoal draws are noise the low level's gradient never uses, and they
        cost most of the relay policy's success in the training rollouts (`benchmarks/exploration_gap.py`;
        BENCHMARKS.md, "The exploration gap").
    """

    variant: Variant = "npg"
    finetune: Finetune = "low"
    low_reward: LowReward = "sparse"
    low_reward_timing: LowRewardTiming = "step"
    high_reward: HighReward = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    high_period: int = 30
    npg: NPGConfig = NPGConfig()  # noqa: RUF009 (frozen)
    npg_high: NPGConfig | None = None
    low_value: ValueConfig | None = None
    high_value: ValueConfig | None = None
    demo_batch_size: int = 128
    iril_capacity: int = 1000
    w_low: int | None = None
    w_high: int | None = None
    finetune_log_std: float | None = None
    high_rollout: HighRollout = "sample"

    def __post_init__(self):
        check_choice("variant", self.variant, VARIANTS)
        check_choice("finetune", self.finetune, FINETUNE)
        check_choice("low_reward", self.low_reward, LOW_REWARDS)
        check_choice("low_reward_timing", self.low_reward_timing, LOW_REWARD_TIMINGS)
        check_choice("high_reward", self.high_reward, HIGH_REWARDS)
        check_choice("high_rollout", self.high_rollout, HIGH_ROLLOUTS)
        if self.high_rollout == "mean" and self.finetune != "low":
            raise ValueError('high_rollout="mean" needs finetune="low": the high level\'s gradient needs its samples')
        check_sizes(self, ("num_rollouts", "num_steps", "high_period", "demo_batch_size"))
        if self.variant == "iril" and self.iril_capacity < self.num_rollouts:
            raise ValueError(
                f"iril_capacity ({self.iril_capacity}) must be >= num_rollouts ({self.num_rollouts})"
            )

    @property
    def uses_demos(self) -> bool:
        return self.variant in ("dapg", "iril")

    @property
    def num_decisions(self) -> int:
        """J = ceil(T / H), high-level decisions per episode."""
        return math.ceil(self.num_steps / self.high_period)


@struct.dataclass
class RRFState:
    """Fine-tuning state of one compound goal (stack K of them along a leading axis to vmap).

    Attributes:
      params: `HierarchicalParams` being fine-tuned.
      value_low: low-level baseline `ValueState`.
      value_high: high-level `ValueState` (finetune="both"), else None.
      relay_data: `RelayData` of the demos (and, for IRIL, the rollout ring buffer); None for NPG-RPL.
      goal: `Goal` (state [S], elements [7]) fine-tuned for.
      iteration: [] int32, k of the DAPG schedule lambda_k.
    """

    params: HierarchicalParams
    value_low: ValueState
    value_high: ValueState | None
    relay_data: RelayData | None
    goal: Goal
    iteration: jax.Array


def with_log_std(params: HierarchicalParams, log_std: float, both: bool) -> HierarchicalParams:
    """`params` with the log-std parameter of the low level (and the high level if `both`) set to `log_std`."""
    params = params.replace(low=set_log_std(params.low, log_std))
    return params.replace(high=set_log_std(params.high, log_std)) if both else params


def _with_capacity(data: RelayData, capacity: int, horizon: int) -> RelayData:
    """The demos of `data` in a RelayData with `capacity` empty rollout slots of at least `horizon` steps."""
    if data.capacity == capacity and data.horizon >= horizon:
        return data
    n = data.num_demos
    return make_relay_data(
        data.states[:n], data.actions[:n], data.lengths[:n], w_low=data.w_low, w_high=data.w_high,
        capacity=capacity, horizon=max(data.horizon, horizon),
    )


# ---------------------------------------------------------------------------------------------------------
# The iteration's steps, as pure functions of the config


def init_state(config: RRFConfig, key: jax.Array, ril_params: HierarchicalParams, relay_data: RelayData | None,
               goal: Goal | None) -> RRFState:
    """The fine-tuning state at iteration 0 (`make_rrf`'s init with the goal resolved): the imitation policy (its
    fine-tuned levels' log-std reset by `finetune_log_std`), fresh value baselines from split(key) (low, high),
    the relay data the variant needs (none for NPG-RPL; IRIL's with `iril_capacity` rollout slots of T + 1 steps)."""
    if goal is None:
        raise ValueError("no goal: pass one to make_rrf or to init")
    if config.uses_demos and relay_data is None:
        raise ValueError(f"variant {config.variant!r} needs relay_data for its demo term")
    if config.variant == "iril":
        relay_data = _with_capacity(relay_data, config.iril_capacity, config.num_steps + 1)
    elif config.variant == "npg":
        relay_data = None
    both = config.finetune == "both"
    if config.finetune_log_std is not None:
        ril_params = with_log_std(ril_params, config.finetune_log_std, both)
    k_low, k_high = jax.random.split(key)
    low_in = ril_params.low.config.obs_dim + ril_params.low.config.goal_dim
    high_in = ril_params.high.config.obs_dim + ril_params.high.config.goal_dim
    return RRFState(
        params=ril_params,
        value_low=make_value(config.low_value_config).init(k_low, low_in),
        value_high=make_value(config.high_value_config).init(k_high, high_in) if both else None,
        relay_data=relay_data,
        goal=goal,
        iteration=jnp.zeros((), jnp.int32),
    )


def sample_demos(config: RRFConfig, key: jax.Array, data: RelayData, level: str) -> dict[str, jax.Array]:
    """DAPG's demo batch of `level` ("low": `sample_low` (s, a, subgoal) tuples; "high": `sample_high` (s, subgoal,
    goal) tuples), `demo_batch_size` draws as `pg.demo_batch`."""
    if level == "low":
        rb = sample_low(key, data, config.demo_batch_size, window=config.w_low)
    else:
        rb = sample_high(key, data, config.demo_batch_size, window=config.w_high, low_window=config.w_low)
    return demo_batch(rb)


def append_iril_rollouts(data: RelayData, ro: Rollout) -> RelayData:
    """IRIL's relabelling step: the B rollouts of T steps into the ring buffer of `data`. A world whose physics
    diverged at step t keeps s_0..s_t (its length); later states are frozen copies."""
    t_len = ro.actions.shape[0]
    lengths = (t_len + 1 - jnp.sum(ro.invalid, axis=0)).astype(jnp.int32)
    actions = jnp.concatenate([ro.actions, jnp.zeros_like(ro.actions[:1])], axis=0)
    return append_rollouts(data, ro.states, actions, lengths)


def update_low(config: RRFConfig, state: RRFState, ro: Rollout, data: RelayData | None,
               key: jax.Array) -> tuple[PolicyParams, ValueState, dict[str, jax.Array]]:
    """Eq. 2: the low level's step on its segment episodes (module docstring), key split into (demo, value).

    Returns:
      (low-level params, value_low, metrics "rrf/low_reward" (mean per valid step), "rrf/low_return" (per
      segment), "npg/*", "value/*").
    """
    k_demo, k_value = jax.random.split(key)
    seg_last = segment_layout(config.num_steps, config.high_period).last
    ok = ro.valid * (1.0 - ro.invalid)  # a diverged step's "next state" is the frozen old one
    rewards = segment_rewards(config.low_reward, config.low_reward_timing, config.eps, ro.states[1:], ro.subgoals,
                              ok, seg_last)
    batch = segment_batch(ro, ro.subgoals, rewards, config.high_period)
    demos = sample_demos(config, k_demo, data, "low") if config.uses_demos else None
    low, value_low, metrics = level_update(config.npg, make_value(config.low_value_config), state.params.low,
                                           state.value_low, batch, k_value, state.iteration, demos=demos)
    return low, value_low, {
        "rrf/low_reward": mean_reward(rewards, ro.valid),
        "rrf/low_return": mean_segment_return(rewards, ro.valid, seg_last),
        **metrics,
    }


def update_high(config: RRFConfig, state: RRFState, ro: Rollout, data: RelayData | None,
                key: jax.Array) -> tuple[PolicyParams, ValueState, dict[str, jax.Array]]:
    """Eq. 3: the high level's step on its semi-MDP of decisions (module docstring), key split into (demo, value).

    Returns:
      (high-level params, value_high, metrics "rrf/high_return" (per episode), "npg_high/*", "value_high/*").
    """
    k_demo, k_value = jax.random.split(key)
    gamma = config.high_npg_config.gamma
    rewards = goal_reward(config.high_reward, config.eps, ro) * ro.valid
    batch = decision_batch(ro, state.goal.state, rewards, config.high_period, gamma)
    demos = sample_demos(config, k_demo, data, "high") if config.uses_demos else None
    high, value_high, metrics = level_update(config.high_npg_config, make_value(config.high_value_config),
                                             state.params.high, state.value_high, batch, k_value, state.iteration,
                                             gamma=gamma**config.high_period, demos=demos)
    return high, value_high, {"rrf/high_return": mean_return(batch.rewards, batch.valid),
                              **high_level_metrics(metrics)}


def update(config: RRFConfig, state: RRFState, ro: Rollout, key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
    """Steps 2-4 of the module docstring on a `Rollout` of B x T steps made with `rollout_key(key)`.

    Returns:
      (state one iteration on, metrics: `pg.episode_metrics` as "rrf/*", "rrf/iteration", `update_low`'s,
      `update_high`'s with finetune="both", "rrf/buffer_rollouts" for IRIL).
    """
    k_low, k_high = jax.random.split(jax.random.split(key)[1])  # [0] was the rollout's (rollout_key)
    data = state.relay_data
    metrics: dict[str, jax.Array] = {}
    if config.variant == "iril":
        data = append_iril_rollouts(data, ro)
        metrics["rrf/buffer_rollouts"] = data.num_rollouts.astype(jnp.float32)

    low, value_low, low_metrics = update_low(config, state, ro, data, k_low)
    metrics.update(low_metrics)
    params = state.params.replace(low=low)
    value_high = state.value_high
    if config.finetune == "both":
        high, value_high, high_metrics = update_high(config, state, ro, data, k_high)
        metrics.update(high_metrics)
        params = params.replace(high=high)

    metrics.update(episode_metrics(ro, "rrf"))
    metrics["rrf/iteration"] = state.iteration.astype(jnp.float32)
    new_state = state.replace(
        params=params,
        value_low=value_low,
        value_high=value_high,
        relay_data=data,
        iteration=state.iteration + 1,
    )
    return new_state, metrics


def training_rollout(env: Any, config: RRFConfig, state: RRFState, key: jax.Array) -> Rollout:
    """Step 1: B relay rollouts of T steps on the state's goal from `rollout_key(key)` (key: the iteration's)."""
    return hierarchical_rollout(env, state.params, rollout_key(key), batch_goal(state.goal, config.num_rollouts),
                                config.num_steps, config.high_period, deterministic=False,
                                high_mean=config.high_rollout == "mean")


def train_iteration(env: Any, config: RRFConfig, state: RRFState,
                    key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
    """Step 1 (`training_rollout`), then `update` (steps 2-4)."""
    return update(config, state, training_rollout(env, config, state, key), key)


def make_rrf(env: Any, config: RRFConfig, goal: Goal | None = None) -> Functions:
    """Builds RRF for `env` (reset/step/State protocol of `rollout`) and `config`.

    Args:
      env: the environment (static; e.g. `KitchenEnv`).
      config: `RRFConfig`.
      goal: default `Goal` (state [S], elements [7]) for `init`; it then lives in `RRFState.goal`.

    Returns:
      RRFFunctions (`pg.Functions`) with
        init(key, ril_params, relay_data=None, goal=None) -> RRFState: relay_data is required for
          dapg/iril (IRIL rebuilds it with `iril_capacity` rollout slots of T + 1 steps; rollout slots it
          already had are dropped if it has to be rebuilt); goal defaults to make_rrf's.
        train_iteration(state, key) -> (state, metrics): one fine-tuning iteration, see the module
          docstring. Metrics (scalars): "rrf/success" (compound goal done at the episode's last step),
          "rrf/success_ever", "rrf/step_completion" (final), "rrf/low_reward" (mean per valid step),
          "rrf/low_return" (mean per segment), "rrf/env_return", "rrf/invalid", "rrf/episodes_done_early",
          "rrf/iteration", "npg/*" and "value/*" of the low level, "npg_high/*", "value_high/*",
          "rrf/high_return" with finetune="both", "rrf/buffer_rollouts" for IRIL.
        update(state, rollout, key) -> (state, metrics): steps 2-4 of the module docstring on a `Rollout` of
          B x T steps made elsewhere with `rollout_key(key)`; key is the whole iteration key, as
          train_iteration's, which is the MJX rollout followed by update (the C MuJoCo rollout of
          `c_rollout.hierarchical_rollout_c` feeds it on a CPU).
    """
    default_goal = goal

    def init_fn(key: jax.Array, ril_params: HierarchicalParams, relay_data: RelayData | None = None,
                goal: Goal | None = None) -> RRFState:
        return init_state(config, key, ril_params, relay_data, default_goal if goal is None else goal)

    def train_iteration_fn(state: RRFState, key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
        return train_iteration(env, config, state, key)

    def update_fn(state: RRFState, ro: Rollout, key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
        return update(config, state, ro, key)

    return Functions(init=init_fn, train_iteration=train_iteration_fn, update=update_fn)


__all__ = [
    "FINETUNE", "HIGH_REWARDS", "HIGH_ROLLOUTS", "LOW_REWARDS", "LOW_REWARD_TIMINGS", "VARIANTS", "RRFConfig",
    "RRFFunctions", "RRFState", "append_iril_rollouts", "init_state", "low_reward", "make_rrf",
    "rollout_key", "sample_demos", "segment_rewards", "train_iteration", "training_rollout", "update",
    "update_high", "update_low", "with_log_std",
]
