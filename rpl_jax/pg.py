"""The policy-gradient step of one policy level, and the rewards, batches and metrics that feed it.

RRF (`rrf`, paper Sec. 4.3) and every fine-tuning baseline (`baselines`) train their policies with this module;
what differs between them is which trajectories, rewards and demos they hand it.

A *level* is one diagonal-Gaussian policy pi(a | o), o = concat(state, goal), trained on B trajectories of T steps.
Arrays are time-major: [T, B, ...]. The levels in this code base:

* a low level (RPL's, HIRO's) or a flat policy: one step per env step; `segment_batch` (each H-step segment is one
  episode of the level; a flat policy is the case H = T);
* a high level: one step per H-step decision, a semi-MDP; `decision_batch` / `semi_mdp_rewards`.

`level_update` is the one update (NPG-RPL, DAPG-RPL, IRIL-RPL and the baselines all go through it):

    V_t     = V_phi(o_t, tau_t),  V_T = 0           tau_t: the value's time feature (steps to go)
    delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t     d_t = 1: nothing is bootstrapped past step t
    A_t     = delta_t + gamma lambda (1 - d_t) A_{t+1}    (GAE, `npg.gae`)
    R_t     = r_t + gamma (1 - d_t) R_{t+1}            (the value's Monte-Carlo target)
    g       = E_pi[grad log pi(a_t | o_t) A~_t] + lambda_k E_D[grad log pi(a | o)]   (A~: whitened A; the demo
              term only with demos: DAPG, Eq. 2-3)
    theta'  = theta + sqrt(delta / g^T F^-1 g) F^-1 g   (`npg.npg_update`, F the Fisher of the on-policy samples)
    phi'    = Adam fit of V_phi to R on the valid samples   (`value.make_value`)
    log sigma' = max(log sigma', min_log_std)          (`networks.clamp_log_std`)

Semi-MDP high level (J = ceil(T / H) decisions at t_j = j H): decision j's reward is
R_j = sum_{k < H} gamma^k r_h(t_j + k) and decisions are discounted by gamma^H, so the high level optimises the
same per-step discounted objective a flat policy would; the last decision is terminal.

PRNG keys: every method's train_iteration(state, K) is update(state, rollout of `rollout_key(K)`, K). The rollout
key is split(K)[0], which under JAX's default partitionable threefry is split(K, n)[0] for every n; the update
draws from the other keys of split(K, n) (RRF n = 2, the baselines n = 3; each method's update says which part is
drawn from which). `level_update` takes the key of its value refit; demo batches are drawn by the caller.

Everything here is pure and unjitted; the policy is applied through `obs_apply` (a module-level function, so jitting
`npg.npg_update` with it static shares one trace).
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple, get_args

import chex
import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.goals import ELEMENT_INDICES, ELEMENTS, Goal
from rpl_jax.networks import PolicyParams, clamp_log_std, policy_apply
from rpl_jax.npg import NPGConfig, gae, npg_update
from rpl_jax.relabel import RelayBatch
from rpl_jax.rollout import Rollout
from rpl_jax.value import ValueConfig, ValueFns, ValueState

LowReward = Literal["sparse", "euclidean", "elementwise"]
LowRewardTiming = Literal["step", "segment_end"]
HighReward = Literal["progress", "env"]
LOW_REWARDS, LOW_REWARD_TIMINGS, HIGH_REWARDS = get_args(LowReward), get_args(LowRewardTiming), get_args(HighReward)
GOAL_REWARDS = LOW_REWARDS + HIGH_REWARDS


# ---------------------------------------------------------------------------------------------------------
# Config checks and the method interface


class LevelSettings:
    """The two levels' update settings of a hierarchical fine-tuning config (`rrf.RRFConfig`, `baselines.HRLConfig`),
    read from its fields `npg`, `npg_high`, `low_value`, `high_value`, `high_period` (H) and `num_steps` (T)."""

    @property
    def high_npg_config(self) -> NPGConfig:
        """The high level's NPG settings (`npg_high`, else `npg`)."""
        return self.npg if self.npg_high is None else self.npg_high

    @property
    def low_value_config(self) -> ValueConfig:
        """The low level's value baseline (`low_value`, else ValueConfig(time_scale=H))."""
        return self.low_value or ValueConfig(time_scale=float(self.high_period))

    @property
    def high_value_config(self) -> ValueConfig:
        """The high level's value baseline (`high_value`, else ValueConfig(time_scale=T))."""
        return self.high_value or ValueConfig(time_scale=float(self.num_steps))


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise ValueError "<name> must be one of [...], got <value>" unless value is in choices."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def check_sizes(config: Any, names: tuple[str, ...]) -> None:
    """`names` of config must be >= 1 and its eps > 0 (the fine-tuning configs' shared checks)."""
    for name in names:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.eps <= 0:
        raise ValueError(f"eps must be > 0, got {config.eps}")


class Functions(NamedTuple):
    """Pure functions of a fine-tuning method (RRF or a baseline).

    init: builds the method's state. train_iteration(state, key) -> (state, metrics) is the MJX rollout of
    `rollout_key(key)` followed by update(state, rollout, key), which takes the same iteration key (a rollout made
    elsewhere, e.g. by C MuJoCo in `c_rollout`, feeds it the same way).
    """

    init: Any
    train_iteration: Any
    update: Any


def rollout_key(key: jax.Array) -> jax.Array:
    """The rollout's key of an iteration key: the first of its split (see the module docstring)."""
    return jax.random.split(key)[0]


def batch_goal(goal: Goal, num_worlds: int) -> Goal:
    """One `Goal` (state [G], elements [7]) -> the same goal for B worlds (state [B, G], elements [B, 7])."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_worlds,) + x.shape), goal)


def obs_apply(params: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The NPG apply_fn of a goal-conditioned policy: obs [M, S + G] = concat(state, goal) -> (mean [M, A],
    log_std [M, A])."""
    s = params.config.obs_dim
    return policy_apply(params, obs[..., :s], obs[..., s:])


def demo_batch(rb: RelayBatch) -> dict[str, jax.Array]:
    """A relabelled demo batch as DAPG's demo term reads it: {"obs" [N, S + G] = concat(state, goal), "actions"
    [N, A] = the level's target (an action, or a subgoal for a high level)}."""
    return {"obs": jnp.concatenate([rb.state, rb.goal], axis=-1), "actions": rb.target}


# ---------------------------------------------------------------------------------------------------------
# Rewards


def low_reward(kind: str, eps: float, next_state: jax.Array, subgoal: jax.Array) -> jax.Array:
    """Reward of reaching a goal (Appendix B) on the state reached: [..., S], [..., S] -> [...].

    kind "sparse": 1(||s' - g||_2 < eps); "euclidean": -||s' - g||_2; "elementwise": sum over the 7 scene elements
    e of 1(||s'[idx_e] - g[idx_e]||_2 < eps) (the robot's entries excluded).

    Args:
      kind: one of LOW_REWARDS.
      eps: threshold.
      next_state: s_{t+1}, the state the action led to.
      subgoal: the goal g (RPL's commanded subgoal, HIRO's target, a flat policy's compound goal).
    """
    if kind == "sparse":
        return (jnp.linalg.norm(next_state - subgoal, axis=-1) < eps).astype(jnp.float32)
    if kind == "euclidean":
        return -jnp.linalg.norm(next_state - subgoal, axis=-1)
    if kind == "elementwise":
        dists = [
            jnp.linalg.norm(next_state[..., list(ELEMENT_INDICES[e])] - subgoal[..., list(ELEMENT_INDICES[e])],
                            axis=-1)
            for e in ELEMENTS
        ]
        return jnp.sum((jnp.stack(dists, axis=-1) < eps).astype(jnp.float32), axis=-1)
    raise ValueError(f"low_reward must be one of {list(LOW_REWARDS)}, got {kind!r}")


def segment_rewards(kind: str, timing: str, eps: float, next_states: jax.Array, subgoals: jax.Array, ok: jax.Array,
                    seg_last: jax.Array) -> jax.Array:
    """A low level's reward per step, [T, B]: r_t = `low_reward`(s_{t+1}, subgoal_t) ok_t, and with timing
    "segment_end" only at segment ends (r_t seg_last_t).

    Args:
      kind: one of LOW_REWARDS.
      timing: "step" (every step of a segment) or "segment_end".
      eps: threshold.
      next_states, subgoals: [T, B, S].
      ok: [T, B] 1 where the step counts (valid and not diverged).
      seg_last: [T] 1 at each segment's last step (`segment_layout`).
    """
    rewards = low_reward(kind, eps, next_states, subgoals) * ok
    if timing == "segment_end":
        return rewards * seg_last[:, None]
    if timing == "step":
        return rewards
    raise ValueError(f"low_reward_timing must be one of {list(LOW_REWARD_TIMINGS)}, got {timing!r}")


def progress_reward(ro: Rollout) -> jax.Array:
    """[T, B] the per-step increase of the env's step completion c of the compound goal, r_t = c_{t+1} - c_t with
    c_0 the completion at reset; it sums to final minus initial completion."""
    previous = jnp.concatenate([ro.initial_completion[None], ro.step_completion[:-1]], axis=0)
    return ro.step_completion - previous


def goal_reward(kind: str, eps: float, ro: Rollout) -> jax.Array:
    """Per-step reward [T, B] on the rollout's compound goal (`ro.goals` [B, G]).

    Args:
      kind: one of GOAL_REWARDS: LOW_REWARDS (`low_reward` of s_{t+1} and the goal state), "progress"
        (`progress_reward`, RRF's high-level reward) or "env" (the env's own reward).
      eps: threshold of "sparse" and "elementwise".
      ro: `Rollout` of T steps and B worlds.
    """
    if kind in LOW_REWARDS:
        return low_reward(kind, eps, ro.states[1:], ro.goals[None])
    if kind == "progress":
        return progress_reward(ro)
    if kind == "env":
        return ro.rewards
    raise ValueError(f"reward must be one of {list(GOAL_REWARDS)}, got {kind!r}")


# ---------------------------------------------------------------------------------------------------------
# Level batches


@struct.dataclass
class LevelBatch:
    """One level's on-policy samples, time-major.

    Attributes:
      obs: [T, B, S + G] policy inputs concat(state, goal).
      actions: [T, B, A] what the level output (actions, or subgoals for a high level).
      rewards: [T, B] rewards (already masked).
      dones: [T, B] 1 where nothing is bootstrapped past step t; the last step is terminal (V_T = 0).
      to_go: [T, B] the value's time feature (steps left in the level's episode).
      valid: [T, B] float 0/1 samples that count.
    """

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    dones: jax.Array
    to_go: jax.Array
    valid: jax.Array


class SegmentLayout(NamedTuple):
    """Per step t of T: last [T] 1 at a segment's last step; to_go [T] steps left in the segment, t included."""

    last: jax.Array
    to_go: jax.Array


def segment_layout(num_steps: int, high_period: int) -> SegmentLayout:
    """H-step segments of a T-step episode (the last one T - H floor((T - 1) / H) steps long):
    last_t = 1(t + 1 = e_t), to_go_t = e_t - t, e_t = min((floor(t / H) + 1) H, T)."""
    t = jnp.arange(num_steps)
    seg_end = jnp.minimum((t // high_period + 1) * high_period, num_steps)
    last = (t + 1 == seg_end).astype(jnp.float32)
    return SegmentLayout(last=last, to_go=(seg_end - t).astype(jnp.float32))


def segment_batch(ro: Rollout, goals: jax.Array, rewards: jax.Array, high_period: int) -> LevelBatch:
    """A per-step level's batch in which each H-step segment is one episode: o_t = concat(s_t, goals_t), the
    segment's last step terminal (d_t = max(last_t, env done_t): no bootstrap across a subgoal switch), and the
    steps left in the segment as the value's time feature. high_period = T is one episode of T steps (a flat policy).

    Args:
      ro: `Rollout` of T steps and B worlds.
      goals: [T, B, G] the level's goal input at each step.
      rewards: [T, B] its rewards.
      high_period: H.
    """
    t_len, b = rewards.shape
    layout = segment_layout(t_len, high_period)
    return LevelBatch(
        obs=jnp.concatenate([ro.states[:-1], goals], axis=-1),
        actions=ro.actions,
        rewards=rewards,
        dones=jnp.maximum(layout.last[:, None], ro.dones),
        to_go=jnp.broadcast_to(layout.to_go[:, None], (t_len, b)),
        valid=ro.valid,
    )


def decision_starts(num_steps: int, high_period: int) -> jax.Array:
    """[J] the decision steps t_j = j H, J = ceil(T / H)."""
    return jnp.arange(math.ceil(num_steps / high_period)) * high_period


class Decisions(NamedTuple):
    """The semi-MDP of a high level: rewards [J, B], dones [J, B], valid [J, B], starts [J]."""

    rewards: jax.Array
    dones: jax.Array
    valid: jax.Array
    starts: jax.Array


def semi_mdp_rewards(rewards: jax.Array, dones: jax.Array, valid: jax.Array, high_period: int,
                     gamma: float) -> Decisions:
    """Per-step rewards -> one discounted reward per H-step decision (module docstring).

    Args:
      rewards: [T, B] per-step high-level rewards (already masked).
      dones: [T, B] env dones.
      valid: [T, B] valid steps.
      high_period: H.
      gamma: per-step discount (decisions are then discounted by gamma^H).

    Returns:
      `Decisions`: rewards R_j = sum_{k < H} gamma^k r(t_j + k) (zero past T), dones (any env done in the segment;
      the last decision terminal), valid of the decision steps, starts t_j = j H; J = ceil(T / H).
    """
    t_len, b = rewards.shape
    starts = decision_starts(t_len, high_period)
    j_len = starts.shape[0]
    pad = j_len * high_period - t_len
    r = jnp.pad(rewards, ((0, pad), (0, 0))).reshape(j_len, high_period, b)
    discount = gamma ** jnp.arange(high_period, dtype=jnp.float32)
    seg_rewards = jnp.einsum("jkb,k->jb", r, discount)
    seg_dones = jnp.pad(dones, ((0, pad), (0, 0))).reshape(j_len, high_period, b).max(axis=1)
    return Decisions(rewards=seg_rewards, dones=seg_dones.at[-1].set(1.0), valid=valid[starts], starts=starts)


def decision_batch(ro: Rollout, goal_state: jax.Array, rewards: jax.Array, high_period: int,
                   gamma: float) -> LevelBatch:
    """A high level's semi-MDP batch: o_j = concat(s_{t_j}, goal), its action the subgoal in force from t_j
    (`ro.subgoals[t_j]`; HIRO replaces it by its relative goal), rewards and dones of `semi_mdp_rewards`, and the
    episode's steps to go T - t_j as the value's time feature. Update it with discount gamma^H.

    Args:
      ro: `Rollout` of T steps and B worlds.
      goal_state: [G] the compound goal's state.
      rewards: [T, B] per-step high-level rewards (already masked).
      high_period: H.
      gamma: per-step discount.
    """
    t_len, b = rewards.shape
    d = semi_mdp_rewards(rewards, ro.dones, ro.valid, high_period, gamma)
    j_len = d.starts.shape[0]
    goal_b = jnp.broadcast_to(goal_state, (j_len, b, goal_state.shape[-1]))
    return LevelBatch(
        obs=jnp.concatenate([ro.states[d.starts], goal_b], axis=-1),
        actions=ro.subgoals[d.starts],
        rewards=d.rewards,
        dones=d.dones,
        to_go=jnp.broadcast_to((t_len - d.starts).astype(jnp.float32)[:, None], (j_len, b)),
        valid=d.valid,
    )


# ---------------------------------------------------------------------------------------------------------
# The level update


def level_update(
    npg_config: NPGConfig,
    value_fns: ValueFns,
    params: PolicyParams,
    value_state: ValueState,
    batch: LevelBatch,
    key: jax.Array,
    iteration: jax.Array,
    gamma: float | None = None,
    demos: dict[str, jax.Array] | None = None,
) -> tuple[PolicyParams, ValueState, dict[str, jax.Array]]:
    """One level's policy-gradient step (module docstring): values, GAE, NPG/DAPG step, value refit, log-std floor.

    Args:
      npg_config: NPG/DAPG settings (gamma unless `gamma` is given, GAE lambda, delta, lambda_k).
      value_fns: `value.make_value` functions of this level's baseline.
      params: the level's `PolicyParams` (input concat(state, goal), applied by `obs_apply`).
      value_state: the baseline's `ValueState`.
      batch: `LevelBatch` of T steps and B trajectories.
      key: PRNG key of the value refit.
      iteration: [] k of the DAPG schedule lambda_k.
      gamma: discount of this level (None: npg_config.gamma; a semi-MDP high level passes gamma^H).
      demos: optional DAPG demo batch {"obs" [N, S + G], "actions" [N, A]} (`demo_batch`).

    Returns:
      (params, value_state, metrics "npg/*" of `npg.npg_update` and "value/*" of the refit).
    """
    t_len, b = batch.rewards.shape
    chex.assert_shape([batch.dones, batch.to_go, batch.valid], (t_len, b))
    chex.assert_rank([batch.obs, batch.actions], 3)
    gamma = npg_config.gamma if gamma is None else gamma
    values = value_fns.predict(value_state.params, batch.obs, batch.to_go)
    values = jnp.concatenate([values, jnp.zeros((1, b), jnp.float32)], axis=0)  # the last step is terminal
    adv, returns = gae(batch.rewards, values, batch.dones, gamma, npg_config.gae_lambda)
    flat = {
        "obs": batch.obs.reshape(t_len * b, -1),
        "actions": batch.actions.reshape(t_len * b, -1),
        "advantages": adv.reshape(-1),
        "mask": batch.valid.reshape(-1),
    }
    new, npg_metrics = npg_update(npg_config, obs_apply, params, flat, iteration, demos)
    value_state, value_metrics = value_fns.fit(
        value_state, key, flat["obs"], batch.to_go.reshape(-1), returns.reshape(-1), flat["mask"]
    )
    return clamp_log_std(new), value_state, {**npg_metrics, **value_metrics}


# ---------------------------------------------------------------------------------------------------------
# Metrics


def mean_reward(rewards: jax.Array, valid: jax.Array) -> jax.Array:
    """[] mean reward per valid step: sum(r valid) / max(sum(valid), 1); rewards, valid [T, B]."""
    return jnp.sum(rewards * valid) / jnp.maximum(jnp.sum(valid), 1.0)


def mean_return(rewards: jax.Array, valid: jax.Array) -> jax.Array:
    """[] mean over the B trajectories of their summed valid rewards; rewards, valid [T, B]."""
    return jnp.mean(jnp.sum(rewards * valid, axis=0))


def mean_segment_return(rewards: jax.Array, valid: jax.Array, seg_last: jax.Array) -> jax.Array:
    """[] summed valid rewards per valid segment (segments counted by their valid last steps, at least 1);
    rewards, valid [T, B], seg_last [T]."""
    return jnp.sum(rewards * valid) / jnp.maximum(jnp.sum(valid * seg_last[:, None]), 1.0)


def episode_metrics(ro: Rollout, prefix: str) -> dict[str, jax.Array]:
    """Per-episode scalars of a rollout, means over its B worlds: "<prefix>/success" (goal done at the last step),
    "success_ever" (at any valid step), "step_completion" (final), "env_return" (summed valid env reward),
    "invalid" (diverged by the end), "episodes_done_early" (not valid at the last step)."""
    return {
        f"{prefix}/success": jnp.mean(ro.success[-1]),
        f"{prefix}/success_ever": jnp.mean(jnp.max(ro.success * ro.valid, axis=0)),
        f"{prefix}/step_completion": jnp.mean(ro.step_completion[-1]),
        f"{prefix}/env_return": jnp.mean(jnp.sum(ro.rewards * ro.valid, axis=0)),
        f"{prefix}/invalid": jnp.mean(ro.invalid[-1]),
        f"{prefix}/episodes_done_early": 1.0 - jnp.mean(ro.valid[-1]),
    }


def high_level_metrics(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """A high level's `level_update` metrics renamed "npg/*" -> "npg_high/*", "value/*" -> "value_high/*"."""
    def rename(k: str) -> str:
        for old, new in (("npg/", "npg_high/"), ("value/", "value_high/")):
            if k.startswith(old):
                return new + k[len(old):]
        return k

    return {rename(k): v for k, v in metrics.items()}


__all__ = [
    "GOAL_REWARDS",
    "HIGH_REWARDS",
    "LOW_REWARDS",
    "LOW_REWARD_TIMINGS",
    "Decisions",
    "Functions",
    "LevelBatch",
    "SegmentLayout",
    "batch_goal",
    "check_choice",
    "check_sizes",
    "decision_batch",
    "decision_starts",
    "demo_batch",
    "episode_metrics",
    "goal_reward",
    "high_level_metrics",
    "level_update",
    "low_reward",
    "mean_return",
    "mean_reward",
    "mean_segment_return",
    "obs_apply",
    "progress_reward",
    "rollout_key",
    "segment_batch",
    "segment_layout",
    "segment_rewards",
    "semi_mdp_rewards",
]
